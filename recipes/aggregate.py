"""Summarise a sweep: ``python recipes/aggregate.py sweep_dir=multirun/wcsac/<date>``.

Groups the sweep's finished runs (those with ``eval.json``) by their overrides without the
seed, and prints mean ± std over seeds of every evaluation metric. Also writes
``summary.json`` in the sweep directory.
"""

from __future__ import annotations

import json
import sys
from collections import defaultdict
from pathlib import Path

import hydra
from omegaconf import DictConfig, OmegaConf

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from torchrl_safe.io import FileFormatError, atomic_write_text, read_json  # noqa: E402
from torchrl_safe.training.config import ConfigError  # noqa: E402
from torchrl_safe.training.schema import validate_known_keys  # noqa: E402


def validate_aggregate_config(cfg) -> None:
    """Check every setting's value (raises :class:`ConfigError`); ``main`` checks the keys first."""
    group_out = cfg.group_out
    shown = OmegaConf.to_container(group_out) if OmegaConf.is_config(group_out) else group_out
    if not isinstance(shown, (list, tuple)) or any(not isinstance(g, str) or not g for g in shown):
        raise ConfigError(f"group_out={shown!r} is not allowed: it must be a list of override names, e.g. "
                          "group_out=[seed] or group_out=[seed,eval_episodes].")
    if cfg.sweep_dir is not None and not isinstance(cfg.sweep_dir, str):
        raise ConfigError(f"sweep_dir={cfg.sweep_dir!r} is not allowed: it must be a directory path.")


def _flat(metrics: dict) -> dict:
    from torchrl_safe.evaluation import per_constraint_scalars

    keys = ("expected_return", "expected_cost", "cost_rate", "violation_rate", "violation_rate_any")
    out = {k: metrics[k] for k in keys if k in metrics}
    out.update({f"cvar_{a}": v for a, v in metrics["cvar"].items()})
    return per_constraint_scalars(out)  # M constraints: expected_cost[0], expected_cost[1], ...


def _read_eval(path: Path) -> dict:
    """The flat metrics of one run's ``eval.json``, or a ``FileFormatError`` naming the file."""
    expected = "an eval.json written by a run's final evaluation"
    metrics = read_json(path, expected)
    try:
        return _flat(metrics)
    except KeyError as err:
        raise FileFormatError(f"{path} is not {expected}: it lacks {err}.") from None
    except (TypeError, AttributeError) as err:
        raise FileFormatError(f"{path} is not {expected}: its metrics are malformed ({err}).") from None


def summarise(sweep_dir: Path, group_out=("seed",)) -> dict:
    groups: dict[str, list[dict]] = defaultdict(list)
    for eval_path in sorted(sweep_dir.rglob("eval.json")):
        run = eval_path.parent
        overrides_path = run / ".hydra" / "overrides.yaml"
        overrides = OmegaConf.to_container(OmegaConf.load(overrides_path)) if overrides_path.exists() else []
        key = ",".join(o for o in overrides if o.split("=")[0] not in group_out) or "(defaults)"
        groups[key].append(_read_eval(eval_path))
    summary = {}
    for key, runs in groups.items():
        stats = {}
        for metric in runs[0]:
            vals = [r[metric] for r in runs if metric in r]
            mean = sum(vals) / len(vals)
            std = (sum((v - mean) ** 2 for v in vals) / max(1, len(vals) - 1)) ** 0.5 if len(vals) > 1 else 0.0
            stats[metric] = {"mean": mean, "std": std}
        summary[key] = {"runs": len(runs), "metrics": stats}
    return summary


def format_summary(summary: dict) -> str:
    if not summary:
        return "no finished runs (no eval.json) found"
    # groups may have different metrics (a sweep over alpha adds each run's own cvar_<alpha>): a column each, "-" where absent
    metrics = list(dict.fromkeys(m for entry in summary.values() for m in entry["metrics"]))
    head = "| setting | runs | " + " | ".join(metrics) + " |"
    lines = [head, "|" + "---|" * (len(metrics) + 2)]
    for key, entry in summary.items():
        cells = [f"{entry['metrics'][m]['mean']:.3f} ± {entry['metrics'][m]['std']:.3f}" if m in entry["metrics"]
                 else "-" for m in metrics]
        lines.append(f"| {key} | {entry['runs']} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


@hydra.main(config_path="../conf", config_name="aggregate", version_base="1.3")
def main(cfg: DictConfig) -> dict:
    try:
        validate_known_keys(cfg, "aggregate")
        validate_aggregate_config(cfg)
    except ConfigError as err:
        raise SystemExit(f"Invalid configuration: {err}") from None
    sweep_dir = Path(cfg.sweep_dir or "")
    if not cfg.sweep_dir or not sweep_dir.is_dir():
        raise SystemExit(f"sweep_dir={cfg.sweep_dir!r} is not a directory: pass the multirun sweep directory.")
    summary = summarise(sweep_dir, tuple(cfg.group_out))
    atomic_write_text(sweep_dir / "summary.json", json.dumps(summary, indent=2))
    print(format_summary(summary))
    return summary


if __name__ == "__main__":
    main()
