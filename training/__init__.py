"""Offline training of Decision Transformers on corridor datasets.

``config`` (presets and validated settings), ``models`` (the GPT trunk and one file per action
tokeniser), ``train`` (the training loop), ``policy`` (playing a trained model). Evaluation in
the environment is passed in as a callback: training never imports the workers.
"""
