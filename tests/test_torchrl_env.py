"""The TorchRL env over the ramp merge: specs, agent group, batching, seeding."""

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import check_env_specs

from ldpd.environment import make_env
from ldpd.envs import ConfigError


def test_check_env_specs_and_keys():
    env = make_env(scenario=2, density="hard", seed=0)
    check_env_specs(env)
    td = env.rollout(20, break_when_any_done=False)
    assert td["agents", "observation"].shape == (20, 8, 5, 7)
    assert td["agents", "action_mask"].shape == (20, 8, 5)
    assert td["next", "agents", "reward"].shape == (20, 8, 1)
    assert td["state"].shape == (20, 16, 8)
    assert td["done"].shape == (20, 1)
    assert ("agents", "done") not in td.keys(True)  # done lives at the root only
    # slots not alive when acting (padding, crashed, left) get no reward; dead slots' masks
    # are all-True so a masked categorical stays finite
    idle = ~td["agents", "alive"]
    assert idle.any() and (td["next", "agents", "reward"][idle] == 0).all()
    assert td["next", "agents", "action_mask"][~td["next", "agents", "alive"]].all()


def test_episode_metrics_on_done_steps():
    env = make_env(scenario=1, density="easy", seed=1)
    td = env.rollout(300, break_when_any_done=False)
    done = td["next", "done"].squeeze(-1)
    assert done.any()
    ep = td["next", "episode"][done]
    assert ((ep["success"] == 0) | (ep["success"] == 1)).all()
    assert ((ep["n_cav"] >= 2) & (ep["n_cav"] <= 4)).all()
    assert (ep["steps"] >= 1).all() and (ep["steps"] <= 100).all()
    assert (td["next", "episode", "steps"][~done] == 0).all()


def test_same_seed_same_rollout_and_episode_seed():
    torch.manual_seed(0)  # rollout() draws random actions from torch's generator
    a = make_env(1, "medium", seed=7).rollout(30, break_when_any_done=False)
    torch.manual_seed(0)
    b = make_env(1, "medium", seed=7).rollout(30, break_when_any_done=False)
    assert torch.equal(a["next", "agents", "observation"], b["next", "agents", "observation"])
    env = make_env(1, "medium", seed=0)
    r1 = env.reset(TensorDict({"episode_seed": torch.tensor([20])}, []))
    r2 = env.reset(TensorDict({"episode_seed": torch.tensor([20])}, []))
    assert torch.equal(r1["agents", "observation"], r2["agents", "observation"])


@pytest.mark.parametrize("parallel", [False, True])
def test_batched_envs(parallel):
    env = make_env(1, "easy", num_envs=2, seed=0, parallel=parallel)
    try:
        check_env_specs(env)
        td = env.rollout(10, break_when_any_done=False)
        assert td.batch_size == (2, 10)
        # workers are seeded apart
        assert not torch.equal(td[0]["agents", "observation"], td[1]["agents", "observation"])
    finally:
        env.close()


def test_make_env_errors():
    with pytest.raises(ConfigError, match="density='extreme'"):
        make_env(1, "extreme")
    with pytest.raises(ConfigError, match="num_envs"):
        make_env(1, "easy", num_envs=0)
    with pytest.raises(ConfigError, match="backend='gpu'"):
        make_env(1, "easy", backend="gpu")


def test_per_env_interface_of_one_highway_env():
    """MergeTorchEnv's per-env interface (batch of one): num_envs, scenario, density, spec_road,
    scenes / scene, counts, and episode_end = the last step's info["episode"]."""
    from ldpd.envs.torchrl_env import MergeTorchEnv

    env = MergeTorchEnv({"scenario": 1, "density": "medium"})
    env.set_seed(2)
    td = env.reset()
    assert env.num_envs == 1 and (env.scenario, env.density) == (1, "medium")
    assert env.spec_road is env.env.spec_road
    (scene,) = env.scenes()
    assert scene.vid.tolist() == env.scene().vid.tolist() == env.scenes([0])[0].vid.tolist()
    n_cav, n_hv = env.counts()
    assert (n_cav.tolist(), n_hv.tolist()) == ([env.env.n_cav], [env.env.n_hv])
    with pytest.raises(IndexError, match="out of range 0..0"):
        env.scenes([1])
    while True:
        td["agents", "action"] = torch.ones(env.n_agents, dtype=torch.int64)  # IDLE
        td = env.step(td)
        if td["next", "done"].item():
            break
        td = td["next"]
    ep = env.last_info["episode"]
    end = env.episode_end(0)
    assert end is not ep and end.keys() == ep.keys()
    assert all(end[k] == ep[k] for k in ep if k != "avg_pet")  # avg_pet may be NaN
    m = env.episode_end(0, td["next", "episode"])  # values of the done step's tensordict
    assert m["steps"] == ep["steps"] and m["reward"] == pytest.approx(ep["reward"], rel=1e-6)
    assert {k: type(v) for k, v in m.items()} == {k: type(v) for k, v in ep.items()}
