"""The registry of exported APPO policies, and exporting a Sample Factory checkpoint into it.

An exported policy is a directory ``<registry>/<name>/`` with ``policy.pt`` (weights and the
few settings the network needs, no optimizer state), ``card.json`` and ``card.md`` (frames
trained, evaluation return mean +- std over the listed seeds, the command that produced it, the
SHA-256 of ``policy.pt``). Names are validated and never used as raw paths.

Listing and reading cards needs no torch (so a bad policy name is refused at once); loading and
exporting networks import it where they start.
"""

from __future__ import annotations

import datetime
import json
import os
import shutil
import tempfile
from pathlib import Path
from typing import TYPE_CHECKING

from datasets.names import NAME_RE, check_name
from datasets.writer import sha256_of

if TYPE_CHECKING:
    from workers.appo_policy import AppoPolicyNet

REPO_REGISTRY = Path(__file__).resolve().parents[1] / "models" / "policies"


def default_registry() -> Path:
    return Path(os.environ.get("CORRIDOR_POLICY_REGISTRY", REPO_REGISTRY))


def check_policy_name(name: str) -> str:
    return check_name("policy", name)


_NETS: dict[tuple, AppoPolicyNet] = {}


class PolicyRegistry:
    def __init__(self, root: Path | None = None):
        self.root = Path(root) if root is not None else default_registry()

    def names(self) -> list[str]:
        if not self.root.is_dir():
            return []
        return sorted(p.name for p in self.root.iterdir() if (p / "card.json").is_file() and NAME_RE.fullmatch(p.name))

    def card(self, name: str) -> dict:
        """The card of an exported policy; KeyError naming the known policies if there is none,
        ValueError naming the file if it is not a readable card."""
        path = self._dir(name) / "card.json"
        try:
            card = json.loads(path.read_text())
        except (OSError, ValueError) as exc:
            raise ValueError(f"{path}: unreadable policy card ({type(exc).__name__}: {exc})") from None
        if not isinstance(card, dict) or not {"name", "sha256", "evaluation"} <= set(card):
            raise ValueError(f"{path}: malformed policy card (needs name, sha256 and evaluation)")
        return card

    def cards(self) -> list[dict]:
        return [self.card(n) for n in self.names()]

    def _dir(self, name: str) -> Path:
        check_policy_name(name)
        path = self.root / name
        if not (path / "card.json").is_file():
            known = ", ".join(self.names()) or "none"
            raise KeyError(f"unknown policy {name!r}; exported policies in {self.root}: {known} (or 'random')")
        return path

    def load_net(self, name: str) -> tuple[AppoPolicyNet, dict]:
        path = self._dir(name) / "policy.pt"
        card = self.card(name)
        digest = sha256_of(path)
        if digest != card["sha256"]:
            raise ValueError(f"{path}: SHA-256 {digest[:16]}… differs from its card's {card['sha256'][:16]}…")
        from workers.appo_policy import load_policy_net  # lazy: torch

        net, _ = load_policy_net(path)
        return net, card

    def load_net_cached(self, name: str) -> AppoPolicyNet:
        """``load_net`` once per policy file version in this process (sessions open many players
        of one policy). The network is in eval mode and shared: play with it, never train it."""
        path = self._dir(name) / "policy.pt"
        st = path.stat()
        key = (str(path.resolve()), st.st_mtime_ns, st.st_size)
        if key not in _NETS:
            _NETS[key] = self.load_net(name)[0]
        return _NETS[key]

    def policy_bytes(self, name: str) -> bytes:
        """The raw policy file (sent to rollout actors, which may run on other machines)."""
        self.load_net(name)  # validates name and checksum
        return (self._dir(name) / "policy.pt").read_bytes()


SF_CHECKPOINT_KEYS = ("model", "env_steps", "train_step")  # what an export reads of a Sample Factory checkpoint


def load_sample_factory_checkpoint(checkpoint: Path) -> tuple[dict, dict]:
    """(checkpoint dict, the experiment's config.json) for a Sample Factory .pth file; FileNotFoundError
    or ValueError naming the file that is missing or is not what Sample Factory writes."""
    import torch

    from workers.appo_policy import check_sample_factory_config

    checkpoint = Path(checkpoint)
    if not checkpoint.is_file():
        raise FileNotFoundError(f"no checkpoint at {checkpoint}")
    config_path = checkpoint.absolute().parent.parent / "config.json"
    if not config_path.is_file():
        raise FileNotFoundError(f"{config_path}: missing; Sample Factory keeps the experiment's config.json two levels "
                                "above its checkpoints (<experiment>/checkpoint_p0/*.pth)")
    try:
        sf_config = json.loads(config_path.read_text())
    except ValueError as exc:
        raise ValueError(f"{config_path}: not valid JSON ({exc}); not a config.json written by Sample Factory") from None
    if not isinstance(sf_config, dict):
        raise ValueError(f"{config_path}: a JSON {type(sf_config).__name__}, not the object Sample Factory writes")
    try:
        check_sample_factory_config(sf_config)
    except ValueError as exc:
        raise ValueError(f"{config_path}: {exc}") from None
    # Our own Sample Factory checkpoints hold numpy scalars, which weights-only loading rejects.
    try:
        ckpt = torch.load(checkpoint, map_location="cpu", weights_only=False)
    except EOFError:
        raise ValueError(f"{checkpoint}: empty, or cut short; not a Sample Factory checkpoint") from None
    except Exception as exc:  # another file fails anywhere inside the unpickler, with any error
        why = (str(exc).strip().splitlines() or [""])[0][:160]
        raise ValueError(f"{checkpoint}: not a torch file Sample Factory wrote ({type(exc).__name__}: {why})") from None
    missing = [k for k in SF_CHECKPOINT_KEYS if not isinstance(ckpt, dict) or k not in ckpt]
    if missing:
        raise ValueError(f"{checkpoint}: not a Sample Factory checkpoint (it has no {', '.join(missing)})")
    return ckpt, sf_config


def export_checkpoint(
    checkpoint: Path,
    name: str,
    *,
    registry: PolicyRegistry,
    episodes: int = 50,
    seed: int = 0,
    num_envs: int = 8,
) -> dict:
    """Write ``registry/name`` from a Sample Factory checkpoint, evaluating it for the card."""
    import torch

    from workers.appo_policy import AppoPolicyNet, BatchedAppoPolicy, convert_sample_factory_state
    from workers.env import ENV_ID, versions
    from workers.evaluation import evaluate  # evaluation plays the real environment
    from workers.policy_knobs import ActionMixing

    check_policy_name(name)
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    final = registry.root / name
    if final.exists():
        raise FileExistsError(f"{final} already exists; export under another --name")
    ckpt, sf_config = load_sample_factory_checkpoint(checkpoint)
    net = AppoPolicyNet(rnn_size=int(sf_config["rnn_size"]))
    net.load_state_dict(convert_sample_factory_state(ckpt["model"]))
    net.eval()
    meta = {
        "rnn_size": int(sf_config["rnn_size"]),
        "env_steps": int(ckpt["env_steps"]),
        "train_step": int(ckpt["train_step"]),
        "source_checkpoint": checkpoint.name,
    }
    registry.root.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{name}.", dir=registry.root))
    try:
        torch.save({"state_dict": net.state_dict(), "meta": meta}, staging / "policy.pt")
        result = evaluate(BatchedAppoPolicy(net, num_envs, ActionMixing(), seed=seed, policy_id=name), episodes, seed=seed, num_envs=num_envs)
        card = {
            "name": name,
            "kind": "appo",
            "env_id": ENV_ID,
            "frames_trained": meta["env_steps"],
            "agent_steps_trained": meta["env_steps"] // int(sf_config.get("env_frameskip", 4)),
            "train_step": meta["train_step"],
            "source_checkpoint": checkpoint.name,
            "evaluation": {**result.to_json(), "actions": "sampled (temperature 1), as Sample Factory plays"},
            "command": export_command(checkpoint, sf_config, name, episodes, seed, num_envs),
            "training": {"sample_factory_command_line": portable_command_line(sf_config), "seed": sf_config.get("seed"),
                         "num_workers": sf_config.get("num_workers"), "num_envs_per_worker": sf_config.get("num_envs_per_worker"),
                         "batch_size": sf_config.get("batch_size"), "rollout": sf_config.get("rollout")},
            "sha256": sha256_of(staging / "policy.pt"),
            "bytes": (staging / "policy.pt").stat().st_size,
            "versions": versions(),
            "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        }
        (staging / "card.json").write_text(json.dumps(card, indent=2))
        (staging / "card.md").write_text(render_card(card))
        staging.chmod(0o755)
        os.replace(staging, final)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    return card


TRAIN_DIR = "$TRAIN_DIR"  # how a card names Sample Factory's train_dir: never a path of the machine that trained


def portable_checkpoint(checkpoint: Path, sf_config: dict) -> str:
    """The checkpoint as ``$TRAIN_DIR/<experiment>/checkpoint_p0/<file>``, or just its file name."""
    train_dir = sf_config.get("train_dir")
    if train_dir:
        try:
            return f"{TRAIN_DIR}/{Path(checkpoint).resolve().relative_to(Path(train_dir).resolve()).as_posix()}"
        except ValueError:
            pass
    return Path(checkpoint).name


def portable_command_line(sf_config: dict) -> str | None:
    """Sample Factory's command line with its train_dir written as ``$TRAIN_DIR``."""
    line, train_dir = sf_config.get("command_line"), sf_config.get("train_dir")
    if not line or not train_dir:
        return line
    return line.replace(f"--train_dir={train_dir}", f"--train_dir={TRAIN_DIR}")


def export_command(checkpoint: Path, sf_config: dict, name: str, episodes: int, seed: int, num_envs: int) -> str:
    """The ``corridor appo export`` command that makes this card, with no machine's paths in it."""
    return (f"corridor appo export {portable_checkpoint(checkpoint, sf_config)} --name {name} --episodes {episodes} "
            f"--seed {seed} --envs {num_envs}")


def render_card(card: dict) -> str:
    ev = card["evaluation"]
    return f"""# {card['name']}

APPO policy for `{card['env_id']}` (Sample Factory 2.1.1, exported without optimizer state).

| | |
|---|---|
| frames trained | {card['frames_trained']:,} ({card['agent_steps_trained']:,} agent steps) |
| evaluation | return {ev['return_mean']:.2f} ± {ev['return_std']:.2f} over {ev['episodes']} episodes (SF units, rewards ×0.01), {ev['actions']} |
| vest reached | {ev['vest_rate']:.0%} of episodes |
| mean episode length | {ev['length_mean']:.0f} steps |
| evaluation seed | {ev['seed']} (per-episode engine seeds in card.json) |
| source checkpoint | `{card['source_checkpoint']}` |
| policy.pt SHA-256 | `{card['sha256']}` |

Trained by Sample Factory with `{card['training']['sample_factory_command_line']}`
(`$TRAIN_DIR`: Sample Factory's train_dir); exported by:

```
{card['command']}
```
"""
