"""What the server knows by name: datasets under ``<home>/datasets``, trained Decision
Transformers under ``<home>/models`` and exported APPO policies in the policy registry.

Names are checked against one pattern before any path is built from them. A name that is not
there is a ``NotFound`` that lists the ones that are; a stored file that cannot be read is
``Unreadable``, naming it relative to the home.
"""

from __future__ import annotations

import contextlib
import json
import time
from pathlib import Path

from datasets.manifest import MANIFEST_NAME
from datasets.names import NAME_RE, check_name
from services.errors import Invalid, NotFound, Unreadable, relative_to_home
from services.policy_factory import (APPO, DT, RANDOM, PolicySource, appo_source, dt_source, random_source,
                                     refuse_unconditioned_target)

MODEL_CARD = "card.json"
RANDOM_MODEL = {"name": RANDOM, "kind": RANDOM, "card": {"description": "uniform random sub-actions (the floor)"}}
DT_CARD_KEYS = ("variant", "pe", "data")


def _dataset_name(data: dict) -> str:
    """The training data's name in a run's data.json (older runs recorded a path)."""
    return data.get("dataset") or Path(data.get("path", "?")).name


class Catalog:
    def __init__(self, home: Path, registry: Path | None = None):
        from workers.policy_registry import PolicyRegistry

        self.home = Path(home)
        self.datasets_dir = self.home / "datasets"
        self.models_dir = self.home / "models"
        self.registry = PolicyRegistry(registry)
        self.registry_path = registry  # the folders are made by what writes into them: a catalog that only reads writes nothing

    # --- datasets -------------------------------------------------------------------------------
    def dataset_names(self) -> list[str]:
        return _names_holding(self.datasets_dir, MANIFEST_NAME)

    def dataset_path(self, name: str, *, exists: bool = True) -> Path:
        path = self.datasets_dir / check_name("dataset", name)
        if exists and not (path / MANIFEST_NAME).is_file():
            raise NotFound(f"unknown dataset {name!r}; datasets: {', '.join(self.dataset_names()) or 'none'}")
        return path

    @contextlib.contextmanager
    def open_dataset(self, name: str):
        """Dataset ``name`` open for reading (a missing shard skipped); NotFound naming the datasets,
        Unreadable naming the bad file relative to the home (reading it inside the block too)."""
        from datasets import DatasetError, TrajectoryDataset

        path = self.dataset_path(name)
        try:
            with TrajectoryDataset.open(path, strict=False) as ds:
                yield ds
        except DatasetError as exc:
            raise Unreadable(self.relative(str(exc))) from None

    def dataset_summary(self, name: str) -> dict:
        with self.open_dataset(name) as ds:
            summary = ds.summary()
        summary["name"] = name
        summary["path"] = name  # the server's paths are its own business
        summary["skipped_shards"] = [self.relative(s) for s in summary["skipped_shards"]]
        return summary

    def datasets(self) -> list[dict]:
        """Every dataset with its episodes, steps and return statistics; one that cannot be read is
        listed with its ``error`` (naming files relative to the home), and the others stand."""
        out = []
        for name in self.dataset_names():
            try:
                s = self.dataset_summary(name)
                out.append({"name": name, "episodes": s["episodes"], "steps": s["steps"], "return": s["return"]})
            except Unreadable as exc:
                out.append({"name": name, "error": str(exc)})
        return out

    def relative(self, text: str) -> str:
        """``text`` with the server's paths written relative to its home."""
        return relative_to_home(text, self.home)

    # --- models ---------------------------------------------------------------------------------
    def dt_names(self) -> list[str]:
        return _names_holding(self.models_dir, MODEL_CARD)

    def dt_card(self, name: str) -> dict:
        """A trained model's card; Unreadable naming the file if it is not a readable card."""
        path = self.models_dir / check_name("model", name) / MODEL_CARD
        try:
            card = json.loads(path.read_text())
        except (OSError, ValueError) as exc:
            raise Unreadable(f"{self.relative(str(path))}: unreadable model card ({type(exc).__name__}: {exc})") from None
        if not isinstance(card, dict):
            raise Unreadable(f"{self.relative(str(path))}: malformed model card (a JSON object expected, got {type(card).__name__})")
        missing = [k for k in DT_CARD_KEYS if k not in card]
        data = card.get("data")
        if not missing and not (isinstance(data, dict) and isinstance(data.get("return"), dict) and "max" in data["return"]):
            missing = ["data.return.max"]
        if missing:
            raise Unreadable(f"{self.relative(str(path))}: malformed model card (no {', '.join(missing)})")
        return card

    def appo_card(self, name: str) -> dict:
        """An exported policy's card; NotFound naming the policies, Unreadable naming an unreadable file."""
        try:
            return self.registry.card(name)
        except KeyError as exc:
            raise NotFound(str(exc.args[0])) from None
        except ValueError as exc:
            raise Unreadable(self.relative(str(exc))) from None

    def model_names(self) -> list[str]:
        return self.dt_names() + [n for n in self.registry.names() if n not in self.dt_names()] + [RANDOM]

    def models(self) -> list[dict]:
        """Every model; one whose card cannot be read is listed with its ``error`` (the others stand)."""
        dt = self.dt_names()
        out = []
        for kind, names, read in ((DT, dt, self.dt_card), (APPO, [n for n in self.registry.names() if n not in dt], self.appo_card)):
            for n in names:
                try:
                    out.append({"name": n, "kind": kind, "card": read(n)})
                except Unreadable as exc:
                    out.append({"name": n, "kind": kind, "error": str(exc)})
        return out + [RANDOM_MODEL]

    def model(self, name: str) -> dict:
        """One model by name (the same entry ``models()`` lists); NotFound naming the models,
        Unreadable naming its card if that cannot be read."""
        if name == RANDOM:
            return RANDOM_MODEL
        check_name("model", name)
        if (self.models_dir / name / MODEL_CARD).is_file():
            return {"name": name, "kind": DT, "card": self.dt_card(name)}
        if name in self.registry.names():
            return {"name": name, "kind": APPO, "card": self.appo_card(name)}
        raise NotFound(f"unknown model {name!r}; models: {', '.join(self.model_names())}")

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
        self.register_dt(name, {"kind": DT, "variant": variant, "pe": pe,
                                "data": {k: data[k] for k in ("episodes", "steps", "return")},
                                "metrics": json.loads(metrics.read_text()) if metrics.is_file() else None, **facts})

    def release_run(self, name: str) -> bool:
        """Free a name a training reserved but never registered (it failed or was cancelled): its
        run directory goes. A registered model (one with a card) is never touched."""
        run_dir = self.models_dir / check_name("model", name)
        if not run_dir.is_dir() or (run_dir / MODEL_CARD).exists():
            return False
        import shutil

        shutil.rmtree(run_dir, ignore_errors=True)
        return True

    def import_run(self, run: Path, name: str):
        """Copy a run trained elsewhere (``corridor train``) in as model ``name``; returns its config.
        ValueError for a bad or taken name or a directory that is not such a run (given as itself or
        as its model.pt)."""
        import shutil

        from services.policy_factory import read_run, run_directory

        check_name("model", name)
        run = run_directory(run)
        try:
            data, cfg = read_run(run)
        except FileNotFoundError as exc:
            raise ValueError(f"{exc.filename}: not found; give a run directory written by `corridor train`") from None
        if (self.models_dir / name).exists() or name in self.model_names():
            raise ValueError(f"model {name!r} already exists (models: {', '.join(self.model_names())})")
        staging = self.models_dir / f".{name}.importing"  # not a model name: renamed into place when complete
        shutil.rmtree(staging, ignore_errors=True)
        staging.mkdir(parents=True)
        for f in ("model.pt", "data.json", "metrics.json"):
            if (run / f).is_file():
                shutil.copy(run / f, staging / f)
        staging.rename(self.models_dir / name)
        self.register_run(name, variant=cfg.model.variant, pe=cfg.model.pe, seed=cfg.seed, dataset=_dataset_name(data),
                          imported_from=run.resolve().name)  # a name, never a path of this machine
        return cfg

    def latest(self, variant: str) -> str | None:
        cards = [m["card"] for m in self.models() if m["kind"] == DT and "card" in m]
        cards = [c for c in cards if c.get("variant") == variant]
        return max(cards, key=lambda c: c["registered"])["name"] if cards else None

    def source(self, name: str, *, seed: int = 0, greedy: bool = False, target_rtg: float | str | None = "auto") -> tuple[PolicySource, dict]:
        """A picklable policy description for playing model ``name``, and facts to record with the result."""
        kind = self.model(name)["kind"]  # NotFound naming the models
        refuse_unconditioned_target(name, kind, target_rtg)
        if kind == RANDOM:
            return random_source(seed, greedy)
        if kind == APPO:
            return appo_source(name, self.registry.root, seed, greedy)
        card = self.dt_card(name)
        return dt_source(self.models_dir / name, card["data"], name=name, variant=card["variant"], pe=card["pe"], seed=seed,
                         greedy=greedy, target_rtg=target_rtg)

    def decision_transformer(self, name: str):
        """(model, card) of a trained Decision Transformer, loaded once per checkpoint; NotFound naming
        the models, Invalid if ``name`` is a model of another kind."""
        model = self.model(name)
        if model["kind"] != DT:
            raise Invalid(f"{name!r} is {model['kind']}, not a Decision Transformer", field="model")
        from training.train import load_model_cached  # lazy: keeps start-up fast

        with self.loading(name):
            dt, _ = load_model_cached(self.models_dir / name / "model.pt")
        return dt, model["card"]

    @contextlib.contextmanager
    def loading(self, name: str):
        """Around loading model ``name``'s stored weights (a checkpoint, an exported policy): a file
        that is missing or is not one is Unreadable, naming it relative to the home."""
        try:
            yield
        except FileNotFoundError as exc:
            raise Unreadable(f"model {name!r} cannot be loaded: {self.relative(str(exc.filename))}: missing") from None
        except (OSError, ValueError) as exc:
            raise Unreadable(f"model {name!r} cannot be loaded: {self.relative(str(exc))}") from None


def _names_holding(folder: Path, file: str) -> list[str]:
    """The valid names of ``folder``'s subfolders that hold ``file`` (none when there is no folder yet)."""
    if not folder.is_dir():
        return []
    return sorted(p.name for p in folder.iterdir() if NAME_RE.fullmatch(p.name) and (p / file).is_file())
