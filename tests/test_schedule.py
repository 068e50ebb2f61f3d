"""The update schedule of the one training loop (train.update_schedule, the teaching schedule)."""

import pytest

from ldpd.config import compose_config
from ldpd.trainer import Trainer
from ldpd.vocab import TEACHER_VALID


def updates_seen(run_dir, overrides, what):
    """Train a smoke run with ``overrides``, and return ``what(batch, kl_weight, steps)`` of
    every call to the students' update, in order."""
    t = Trainer(compose_config(["experiment=smoke", "train.progress=none", *overrides]), run_dir)
    seen = []
    update = t.algo.update

    def spy(batch, kl_weight=0.0, **steps):
        seen.append(what(batch, kl_weight, steps))
        return update(batch, kl_weight=kl_weight, **steps)

    t.algo.update = spy
    t.train()
    return seen


@pytest.mark.parametrize("schedule, shapes", [("episode", [(1, 50)] * 3), ("batch", [(3, 50)])])
def test_update_schedule_one_update_per_episode_at_any_num_envs(tmp_path, schedule, shapes):
    """The paper's A2C updates once per 100-step episode: with env.num_envs=3 a batch of 3 x 50
    steps makes three updates, one on each env's steps (train.update_schedule=episode); batch,
    the default, makes one."""
    seen = updates_seen(tmp_path / schedule, ["env.num_envs=3", "train.episodes=1",
                                              f"train.update_schedule={schedule}"],
                        lambda batch, w, steps: tuple(batch.shape))
    assert seen[:len(shapes)] == shapes and len(seen) % len(shapes) == 0


def test_lambda_floor_keeps_the_kl_term_not_the_extra_steps(tmp_path):
    """teaching.lambda_floor=0.5: the batches of the teaching phase get the teaching steps
    (4 x 4, KL-only beyond the algorithm's 1 x 1) and lambda from 10 down; every batch after it
    gets lambda 0.5 and the algorithm's own steps."""
    seen = updates_seen(tmp_path / "floor", [
        "algo=ldpd", "env.num_envs=2", "+env.overrides.duration=8", "teaching.episodes=3",
        "train.episodes=8", "teaching.execute=student", "teaching.extra_steps=kl",
        "teaching.lambda_floor=0.5"], lambda batch, w, steps: (w, steps))
    taught = [s for w, s in seen if w > 0.5]
    after = [(w, s) for w, s in seen if w <= 0.5]
    assert taught and after and seen[0][0] == 10.0
    assert all(s == {"epochs": 4, "minibatches": 4, "kl_only_after": 1} for s in taught)
    assert all(w == 0.5 and s == {} for w, s in after)


def test_lambda_floor_until_decays_the_floor_and_then_turns_the_teacher_off(tmp_path):
    """teaching.lambda_floor=0.5 teaching.lambda_floor_until=6 with 2 envs a batch (the first
    batches start at episodes 0, 2, 4, 6): lambda 10 while taught, the floor 0.5 at episode 2,
    half of it at 4 (half way from 2 to 6), then 0 and no new teacher labels in the batches."""
    # the first step of a batch is the previous one's last observation, labelled before the
    # switch; from the second on, labels are this batch's
    seen = updates_seen(tmp_path / "until", [
        "algo=ldpd", "env.num_envs=2", "+env.overrides.duration=8", "teaching.episodes=2",
        "train.episodes=10", "teaching.execute=student", "teaching.lambda_floor=0.5",
        "teaching.lambda_floor_until=6"],
        lambda batch, w, steps: (w, bool(batch.get(TEACHER_VALID)[:, 1:].any())))
    assert [w for w, _ in seen[:4]] == pytest.approx([10.0, 0.5, 0.25, 0.0])
    assert [labelled for _, labelled in seen[:3]] == [True, True, True]
    assert all(w == 0.0 and not labelled for w, labelled in seen[3:])


@pytest.mark.parametrize("mode", ["fixed", "rotating"])
def test_interval_evaluation_seeds_fixed_or_rotating(tmp_path, mode):
    """eval.interval_seeds: fixed (the default, the lineage's test seeds) evaluates every point
    on the same train.eval_episodes seeds, 100 000 and 100 001; rotating gives point k (its
    episode // train.eval_every) the seeds 100 000 + 2k and 100 001 + 2k."""
    cfg = compose_config(["experiment=smoke", "train.progress=none", "train.eval_episodes=2",
                          f"eval.interval_seeds={mode}"])
    t = Trainer(cfg, tmp_path / mode)
    points = []
    evaluate = t.evaluate

    def spy(seeds, phase):
        if phase == "eval":
            points.append((t.episode // 3, list(seeds)))
        return evaluate(seeds, phase)

    t.evaluate = spy
    t.train()
    assert len(points) >= 3 and [k for k, _ in points] == sorted({k for k, _ in points})
    for k, seeds in points:
        first = 100_000 + (2 * k if mode == "rotating" else 0)
        assert seeds == [first, first + 1]


def test_rotating_interval_seeds_leave_training_and_the_final_evaluation_alone(tmp_path):
    """Only the interval points' episodes change with eval.interval_seeds=rotating: every
    training column of metrics.csv and the final eval.json are those of the fixed run."""
    import csv
    import json

    rows, finals = {}, {}
    for mode in ("fixed", "rotating"):
        cfg = compose_config(["experiment=smoke", "algo=ldpd", "train.progress=none",
                              "train.episodes=9", f"eval.interval_seeds={mode}"])
        Trainer(cfg, tmp_path / mode).train()
        rows[mode] = list(csv.DictReader(open(tmp_path / mode / "metrics.csv")))
        finals[mode] = json.loads((tmp_path / mode / "eval.json").read_text())
    losses = [k for k in rows["fixed"][0] if k.startswith("loss") or k in ("episode", "kl_weight")]
    assert len(losses) >= 4
    for k in losses:
        assert [r[k] for r in rows["fixed"]] == [r[k] for r in rows["rotating"]], k
    assert [r["eval_reward"] for r in rows["fixed"]] != [r["eval_reward"] for r in rows["rotating"]]
    assert finals["fixed"] == finals["rotating"]
