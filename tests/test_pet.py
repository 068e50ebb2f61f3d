"""The vectorised PET (``merge_pet_batch``, used by both backends) against the per-pair
definition written as plain loops (the reference below), on synthetic and simulated episodes."""

from __future__ import annotations

import numpy as np

from ldpd.envs.metrics import (ABSENT, ELSEWHERE, ON_CONFLICT_LANE, ON_MERGE_LANE, merge_pet,
                               merge_pet_batch)


def _crossing(t, x, ok, threshold, start):
    idx = np.flatnonzero((x[start:] >= threshold) & ok[start:])
    if idx.size == 0:
        return None
    f = start + int(idx[0])
    if f == 0 or not ok[f - 1] or x[f - 1] >= threshold:
        return float(t[f])
    frac = (threshold - x[f - 1]) / (x[f] - x[f - 1])
    return float(t[f - 1] + frac * (t[f] - t[f - 1]))


def reference_pet(t, x, lane, length, zone):
    """The definition of ldpd.envs.metrics, one merger and one other vehicle at a time."""
    T, N = x.shape
    pets = []
    on_main = lane == ON_CONFLICT_LANE
    for m in range(N):
        was_merging = np.maximum.accumulate(lane[:, m] == ON_MERGE_LANE)
        entered = np.flatnonzero(was_merging & on_main[:, m])
        if entered.size == 0:
            continue
        f_m = int(entered[0])
        x_m = x[f_m, m]
        if not zone[0] <= x_m <= zone[1]:
            continue
        m_in = float(t[f_m])
        m_out = _crossing(t, x[:, m], on_main[:, m], x_m + length, f_m)
        before, after, overlap = None, None, []
        for j in range(N):
            if j == m:
                continue
            j_in = _crossing(t, x[:, j], on_main[:, j], x_m - length, 0)
            j_out = _crossing(t, x[:, j], on_main[:, j], x_m + length, 0)
            if j_in is None or j_out is None:
                if j_in is not None and m_out is None:
                    overlap.append(0.0)
                continue
            if j_out <= m_in:
                before = m_in - j_out if before is None else min(before, m_in - j_out)
            elif m_out is not None and j_in >= m_out:
                after = j_in - m_out if after is None else min(after, j_in - m_out)
            else:
                overlap.append(0.0)
        pets += [p for p in (before, after) if p is not None] + overlap
    return pets


def test_batch_equals_the_per_pair_definition_on_random_episodes():
    """400 synthetic episodes of 8 vehicles with non-monotone x, lane switches, absences and
    ragged lengths (n_frames): the same PET lists, value for value and in order."""
    rng = np.random.default_rng(0)
    E, T, N = 400, 60, 8
    t = np.arange(T) / 15.0
    x = 300 + np.cumsum(rng.normal(1.2, 1.5, (E, T, N)), axis=1) + rng.uniform(0, 60, (E, 1, N))
    lane = rng.choice([ON_CONFLICT_LANE, ON_MERGE_LANE, ELSEWHERE], size=(E, T, N),
                      p=[0.6, 0.25, 0.15]).astype(np.int8)
    lane = np.where(rng.random((E, T, N)) < 0.05, ABSENT, lane).astype(np.int8)
    x = np.where(lane == ABSENT, -1e9, x)
    x[:, 10:12, 0] = 340.0  # exact ties with thresholds happen on grids
    nf = rng.integers(2, T + 1, E)
    got = merge_pet_batch(t, x, lane, 5.0, (320, 420), nf)
    want = [reference_pet(t[:n], x[e, :n], lane[e, :n], 5.0, (320, 420))
            for e, n in enumerate(nf)]
    assert got == want
    assert sum(len(p) for p in want) > 1000  # the cases are not empty
    assert any(0.0 in p for p in want) and any(p and max(p) > 0 for p in want)
    assert merge_pet(t, x[3], lane[3], 5.0, (320, 420)) == reference_pet(t, x[3], lane[3], 5.0,
                                                                          (320, 420))


def test_batched_env_pet_equals_the_definition():
    """Every episode finished by the batched env (scenario 1 medium, random drivers): its
    avg_pet is the mean of the reference PET list of its recorded frames."""
    from ldpd.sim.batched import BatchedMergeEnv

    env = BatchedMergeEnv({"scenario": 1, "density": "medium"}, num_envs=32, seed=2)
    rng = np.random.default_rng(0)
    zone = (env.spec_road.merge_start, env.spec_road.merge_end)
    checked = with_pet = 0
    for _ in range(60):
        m = env.action_masks()
        a = np.argmax(np.where(m, rng.gumbel(size=m.shape), -np.inf), axis=-1)
        out = env.step_arrays(a)
        done = np.flatnonzero(out["done"])
        for b in done:
            n = int(env.steps[b]) * env.frames + 1
            ref = reference_pet(env._tgrid[:n], np.nan_to_num(env.x_hist[b, :n], nan=-1e9),
                                env.code_hist[b, :n], 5.0, zone)
            assert env.episode_pets(b) == ref
            got = out["episode"]["avg_pet"][b]
            assert (np.isnan(got) and not ref) or got == np.mean(ref)
            checked += 1
            with_pet += bool(ref)
        env._reset_envs(done, None)
    assert checked > 30 and with_pet > 5


def test_merge_pet_rejects_mismatched_shapes():
    import pytest

    t = np.arange(4) / 15.0
    with pytest.raises(ValueError, match=r"got \[4, 3\] and \[4, 2\]"):
        merge_pet(t, np.zeros((4, 3)), np.zeros((4, 2), dtype=np.int8), 5.0, (320, 420))
    assert merge_pet(t[:0], np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int8), 5.0,
                     (320, 420)) == []
