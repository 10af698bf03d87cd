"""The API's routers, one ``APIRouter`` per resource; ``create_app`` includes each of them."""

from services.api.routes import datasets, evaluations, inference, models, ops, rollouts, schedules, trainings

__all__ = ["datasets", "evaluations", "inference", "models", "ops", "rollouts", "schedules", "trainings"]
