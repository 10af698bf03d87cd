"""The API's routers, one ``APIRouter`` per resource; ``create_app`` includes each of them."""

from services.api.routes import analyses, datasets, evaluations, inference, media, models, ops, rollouts, schedules, trainings, ui

__all__ = ["analyses", "datasets", "evaluations", "inference", "media", "models", "ops", "rollouts", "schedules", "trainings", "ui"]
