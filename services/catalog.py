"""What the server knows by name: datasets under ``<home>/datasets``, trained Decision
Transformers under ``<home>/models`` and exported APPO policies in the policy registry.

Names are checked against one pattern before any path is built from them, and a name that is
not there is a ``KeyError`` that lists the ones that are.
"""

from __future__ import annotations

import json
import re
import time
from pathlib import Path

from services.policies import PolicySource

NAME_PATTERN = r"^[a-z0-9][a-z0-9_-]{0,63}$"  # (the API's pydantic patterns; Python checks use fullmatch)
NAME_RE = re.compile(r"[a-z0-9][a-z0-9_-]{0,63}")
MODEL_CARD = "card.json"
RANDOM_MODEL = {"name": "random", "kind": "random", "card": {"description": "uniform random sub-actions (the floor)"}}


def check_name(kind: str, name: str) -> str:
    if not isinstance(name, str) or not NAME_RE.fullmatch(name):
        raise ValueError(f"invalid {kind} name {name!r}: 1-64 lower-case letters, digits, '_' or '-', starting with a letter or digit")
    return name


def _dataset_name(data: dict) -> str:
    """The training data's name in a run's data.json (older runs recorded a path)."""
    return data.get("dataset") or Path(data.get("path", "?")).name


class Catalog:
    def __init__(self, home: Path, registry: Path | None = None):
        from workers.policies import PolicyRegistry

        self.home = Path(home)
        self.datasets_dir = self.home / "datasets"
        self.models_dir = self.home / "models"
        self.registry = PolicyRegistry(registry)
        self.registry_path = registry
        for d in (self.datasets_dir, self.models_dir):
            d.mkdir(parents=True, exist_ok=True)

    # --- datasets -------------------------------------------------------------------------------
    def dataset_names(self) -> list[str]:
        return sorted(p.name for p in self.datasets_dir.iterdir() if NAME_RE.fullmatch(p.name) and (p / "manifest.json").is_file())

    def dataset_path(self, name: str, *, exists: bool = True) -> Path:
        path = self.datasets_dir / check_name("dataset", name)
        if exists and not (path / "manifest.json").is_file():
            raise KeyError(f"unknown dataset {name!r}; datasets: {', '.join(self.dataset_names()) or 'none'}")
        return path

    def dataset_summary(self, name: str) -> dict:
        from datasets import TrajectoryDataset

        with TrajectoryDataset.open(self.dataset_path(name), strict=False) as ds:
            summary = ds.summary()
        summary["name"] = name
        summary["path"] = name  # the server's paths are its own business
        return summary

    # --- models ---------------------------------------------------------------------------------
    def dt_names(self) -> list[str]:
        return sorted(p.name for p in self.models_dir.iterdir() if NAME_RE.fullmatch(p.name) and (p / MODEL_CARD).is_file())

    def dt_card(self, name: str) -> dict:
        return json.loads((self.models_dir / name / MODEL_CARD).read_text())

    def model_names(self) -> list[str]:
        return self.dt_names() + [n for n in self.registry.names() if n not in self.dt_names()] + ["random"]

    def models(self) -> list[dict]:
        out = [{"name": n, "kind": "decision-transformer", "card": self.dt_card(n)} for n in self.dt_names()]
        out += [{"name": c["name"], "kind": "appo", "card": c} for c in self.registry.cards() if c["name"] not in self.dt_names()]
        return out + [RANDOM_MODEL]

    def model(self, name: str) -> dict:
        """One model by name (the same entry ``models()`` lists); KeyError naming the models."""
        if name == "random":
            return RANDOM_MODEL
        check_name("model", name)
        if (self.models_dir / name / MODEL_CARD).is_file():
            return {"name": name, "kind": "decision-transformer", "card": self.dt_card(name)}
        if name in self.registry.names():
            return {"name": name, "kind": "appo", "card": self.registry.card(name)}
        raise KeyError(f"unknown model {name!r}; models: {', '.join(self.model_names())}")

    def register_dt(self, name: str, card: dict) -> None:
        """The card makes a run directory under models/ a model."""
        path = self.models_dir / check_name("model", name) / MODEL_CARD
        tmp = path.with_suffix(".tmp")
        tmp.write_text(json.dumps({**card, "name": name, "registered": time.time()}, indent=2))
        tmp.replace(path)

    def register_run(self, name: str, *, variant: str, pe: str, **facts) -> None:
        """Register ``models/<name>``, a run written by training, with what its data.json and
        metrics.json say and the given facts (seed, dataset, ...)."""
        run_dir = self.models_dir / check_name("model", name)
        data = json.loads((run_dir / "data.json").read_text())
        metrics = run_dir / "metrics.json"
        self.register_dt(name, {"kind": "decision-transformer", "variant": variant, "pe": pe,
                                "data": {k: data[k] for k in ("episodes", "steps", "return")},
                                "metrics": json.loads(metrics.read_text()) if metrics.is_file() else None, **facts})

    def import_run(self, run: Path, name: str):
        """Copy a run trained elsewhere (``corridor train``) in as model ``name``; returns its config.
        ValueError for a bad or taken name or a directory that is not such a run."""
        import shutil

        from training.train import load_model

        check_name("model", name)
        run = Path(run)
        try:
            _, cfg = load_model(run / "model.pt")
            data = json.loads((run / "data.json").read_text())
            missing = [k for k in ("episodes", "steps", "return") if k not in data]
        except FileNotFoundError as exc:
            raise ValueError(f"{exc.filename}: not found; give a run directory written by `corridor train`") from None
        if missing:
            raise ValueError(f"{run / 'data.json'} lacks {', '.join(missing)}: not a run written by `corridor train`")
        if (self.models_dir / name).exists() or name in self.model_names():
            raise ValueError(f"model {name!r} already exists (models: {', '.join(self.model_names())})")
        staging = self.models_dir / f".{name}.importing"  # not a model name: renamed into place when complete
        shutil.rmtree(staging, ignore_errors=True)
        staging.mkdir()
        for f in ("model.pt", "data.json", "metrics.json"):
            if (run / f).is_file():
                shutil.copy(run / f, staging / f)
        staging.rename(self.models_dir / name)
        self.register_run(name, variant=cfg.model.variant, pe=cfg.model.pe, seed=cfg.seed, dataset=_dataset_name(data),
                          imported_from=run.resolve().name)  # a name, never a path of this machine
        return cfg

    def latest(self, variant: str) -> str | None:
        cards = [self.dt_card(n) for n in self.dt_names()]
        cards = [c for c in cards if c.get("variant") == variant]
        return max(cards, key=lambda c: c["registered"])["name"] if cards else None

    def source(self, name: str, *, seed: int = 0, greedy: bool = False, target_rtg: float | str | None = "auto") -> tuple[PolicySource, dict]:
        """A picklable policy description for evaluation, and facts to record with the result."""
        kind = self.model(name)["kind"]
        if kind == "random":
            return PolicySource("random", "random", seed, greedy), {"model": name, "kind": kind}
        if kind == "appo":
            return (PolicySource("appo", name, seed, greedy, registry=str(self.registry.root)), {"model": name, "kind": kind})
        card = self.dt_card(name)
        if target_rtg in (None, "auto"):
            target = float(card["data"]["return"]["max"])
            extra = {"target_rtg_source": "max episode return of the training data"}
        else:
            target, extra = float(target_rtg), {}
        run_dir = self.models_dir / name
        return (PolicySource("dt", str(run_dir), seed, greedy, target),
                {"model": name, "kind": kind, "variant": card["variant"], "pe": card["pe"], "target_rtg": target, **extra})
