"""Metric sinks: ``metrics.csv`` always (one row per evaluation point), wandb when asked."""

from __future__ import annotations

import csv
import math
import os
from pathlib import Path

CSV_COLUMNS = ["episode", "frames", "eval_reward", "eval_reward_std", "collision_rate",
               "success_rate", "avg_speed", "avg_pet", "wall_s", "sps", "train_reward",
               "train_success", "kl_weight", "loss_objective", "loss_critic", "loss_entropy",
               "loss_kl_teacher", "entropy", "approx_kl", "clipfrac", "explained_variance"]


def _fmt(v):
    if v is None:
        return ""
    if isinstance(v, float):
        return "nan" if math.isnan(v) else f"{v:.6g}"
    return v


class CSVLogger:
    def __init__(self, path: Path, extra_columns: list[str] | None = None):
        self.path = Path(path)
        self.columns = CSV_COLUMNS + [c for c in (extra_columns or []) if c not in CSV_COLUMNS]
        if not self.path.exists():
            with self.path.open("w", newline="") as f:
                csv.writer(f).writerow(self.columns)

    def log(self, row: dict) -> None:
        new = [k for k, v in row.items() if k not in self.columns
               and (v is None or isinstance(v, (int, float, str)))]
        if new:  # e.g. a teacher fallback category seen for the first time: widen the table
            with self.path.open(newline="") as f:
                old = list(csv.DictReader(f))
            self.columns += new
            with self.path.open("w", newline="") as f:
                w = csv.writer(f)
                w.writerow(self.columns)
                for r in old:
                    w.writerow([r.get(c, "") for c in self.columns])
        with self.path.open("a", newline="") as f:
            csv.writer(f).writerow([_fmt(row.get(c)) for c in self.columns])

    def close(self) -> None:
        pass


class WandbLogger:
    """wandb, offline unless WANDB_MODE or logger.wandb_mode says otherwise (no account needed)."""

    def __init__(self, run_dir: Path, project: str, config: dict, name: str,
                 mode: str | None = None):
        import wandb

        mode = mode or os.environ.get("WANDB_MODE") or "offline"
        self.run = wandb.init(project=project, name=name, dir=str(run_dir), config=config,
                              mode=mode, reinit="finish_previous")

    def log(self, row: dict) -> None:
        data = {k: v for k, v in row.items() if isinstance(v, (int, float)) and k != "episode"}
        self.run.log(data, step=int(row["episode"]))

    def close(self) -> None:
        self.run.finish()


class Loggers:
    def __init__(self, sinks):
        self.sinks = sinks

    def log(self, row: dict) -> None:
        for s in self.sinks:
            s.log(row)

    def close(self) -> None:
        for s in self.sinks:
            s.close()
