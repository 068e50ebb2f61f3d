"""The update schedule of the one training loop (train.update_schedule)."""

import pytest

from ldpd.config import compose_config
from ldpd.trainer import Trainer


@pytest.mark.parametrize("schedule, shapes", [("episode", [(1, 50)] * 3), ("batch", [(3, 50)])])
def test_update_schedule_one_update_per_episode_at_any_num_envs(tmp_path, schedule, shapes):
    """The paper's A2C updates once per 100-step episode: with env.num_envs=3 a batch of 3 x 50
    steps makes three updates, one on each env's steps (train.update_schedule=episode); batch,
    the default, makes one."""
    cfg = compose_config(["experiment=smoke", "env.num_envs=3", "train.progress=none",
                          "train.episodes=1", f"train.update_schedule={schedule}"])
    t = Trainer(cfg, tmp_path / schedule)
    seen = []
    update = t.algo.update

    def spy(batch, **kw):
        seen.append(tuple(batch.shape))
        return update(batch, **kw)

    t.algo.update = spy
    t.train()
    assert seen[:len(shapes)] == shapes and len(seen) % len(shapes) == 0
