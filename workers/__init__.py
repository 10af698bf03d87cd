"""Environment stepping, policies and rollout workers that turn episodes into datasets.

Kept import-light: ``gymnasium`` loads ``workers.gym_plugin`` on import, which must not pull in
ViZDoom or torch.
"""
