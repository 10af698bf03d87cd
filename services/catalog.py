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


def check_name(kind: str, name: str) -> str:
    if not isinstance(name, str) or not NAME_RE.fullmatch(name):
        raise ValueError(f"invalid {kind} name {name!r}: 1-64 lower-case letters, digits, '_' or '-', starting with a letter or digit")
    return name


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
        out.append({"name": "random", "kind": "random", "card": {"description": "uniform random sub-actions (the floor)"}})
        return out

    def model(self, name: str) -> dict:
        for m in self.models():
            if m["name"] == name:
                return m
        check_name("model", name)
        raise KeyError(f"unknown model {name!r}; models: {', '.join(self.model_names())}")

    def register_dt(self, name: str, card: dict) -> None:
        """Called when a training finishes: the card makes the run a model."""
        path = self.models_dir / check_name("model", name) / MODEL_CARD
        tmp = path.with_suffix(".tmp")
        tmp.write_text(json.dumps({**card, "name": name, "registered": time.time()}, indent=2))
        tmp.replace(path)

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
