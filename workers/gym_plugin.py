"""Gymnasium plugin hook: registers ``corridor/DeadlyCorridor-v0`` when gymnasium is imported."""

ENV_NAME = "DeadlyCorridor-v0"


def register_envs() -> None:
    # gymnasium calls this inside its "corridor" namespace, so the id becomes corridor/DeadlyCorridor-v0
    from gymnasium.envs.registration import register

    register(id=ENV_NAME, entry_point="workers.env:DeadlyCorridorEnv")
