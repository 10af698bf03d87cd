"""Decision Transformer models: one shared GPT trunk (gpt.py) and one short file per action tokeniser."""

from training.models.gpt import DecisionTransformer

__all__ = ["DecisionTransformer"]
