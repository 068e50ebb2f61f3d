"""How well can a student imitate its teacher from what it observes? (``python -m ldpd.imitation``)

Distillation (``ldpd.students.distill``) pulls each student towards the teacher's action on the
student's own observation (paper eq. 1: the ego and its nearest neighbours). The teacher decides
on more than that: the whole road, IDM/MOBIL predictions, time-to-conflict. So the best any
student network can do is bounded by how far the teacher's action is a function of the
observation. This measures that bound offline: it fits the students' actor network
(``ldpd.students.networks.ActorNet``, the same layers) by cross-entropy to the teacher's
actions in recorded episodes and reports, on held-out episodes, the share of steps where its
argmax is the teacher's action and the mean probability it gives that action (a student that
samples, as the evaluation does, takes another action on the rest of the steps).

    python -m ldpd.evaluate driver=expert scenario=2 density=easy eval.seeds=[1000,...] \\
        hydra.run.dir=outputs/teacher_s2_easy        # the teacher drives, recorded
    python -m ldpd.imitation outputs/teacher_s2_easy  # the ceiling

Labels: a frame's recorded teacher action where it has one (a run while taught), else the
action taken (a recording where the teacher drove). Episodes are split, not steps, so that the
test episodes are unseen; same seed, same numbers. Use seeds other than the 30 final
evaluation seeds for the recording, so nothing is fitted on them.
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np

from ldpd.record.errors import RecordError
from ldpd.vocab import ACTION_LABELS, N_ACTIONS

PROG = "ldpd.imitation"


class ImitationError(ValueError):
    pass


def labelled_steps(paths) -> dict:
    """Every acting CAV-step of the finished episodes under ``paths``: ``obs`` [n, K, F],
    ``mask`` [n, 5], ``label`` [n] (the teacher's action), ``episode`` [n] (a running index
    over the episodes, for the split)."""
    from ldpd.record import list_episodes, load_episode

    obs, mask, label, episode = [], [], [], []
    n_ep = 0
    for path in paths:
        for info in list_episodes(path):
            if info.outcome == "incomplete":
                continue
            ep = load_episode(info.file, info.episode)
            steps = len(label)
            for f in ep["frames"]:
                a = f["agents"]
                alive = np.asarray(a["alive"], bool)
                act = np.asarray(a["action"], np.int64)
                t = f.get("teacher")
                if t is not None:  # taught: the teacher's advice, where it gave one
                    act = np.asarray(t["action"], np.int64)
                    alive = alive & (act >= 0)
                if not alive.any():
                    continue
                obs.append(np.asarray(a["observation"], np.float32)[alive])
                mask.append(np.asarray(a["action_mask"], bool)[alive])
                label.append(act[alive])
                episode.append(np.full(int(alive.sum()), n_ep))
            n_ep += len(label) > steps  # an episode without an acting CAV-step is not one
    if not label:
        raise ImitationError("no finished episode with an acting CAV in "
                             f"{', '.join(map(str, paths))}")
    shapes = sorted({o.shape[1:] for o in obs})
    if len(shapes) > 1:  # e.g. runs recorded with different env.overrides.obs_vehicles
        raise ImitationError(f"the recordings' observations differ in shape ({shapes}): fit "
                             "one observation layout at a time")
    out = {"obs": np.concatenate(obs), "mask": np.concatenate(mask),
           "label": np.concatenate(label), "episode": np.concatenate(episode)}
    top = N_ACTIONS - 1
    bad = ~out["mask"][np.arange(len(out["label"])), np.clip(out["label"], 0, top)] \
        | (out["label"] < 0) | (out["label"] > top)
    if bad.any():
        raise ImitationError(f"{int(bad.sum())} step(s) label an action outside 0..{top} or one "
                             "the action mask forbids: not a recording of a driver's actions")
    return out


def fit(data: dict, *, epochs: int = 30, hidden=(128, 128), test_share: float = 0.2,
        seed: int = 0, lr: float = 1e-3, batch: int = 256) -> dict:
    """Fit the actor network to ``data`` (``labelled_steps``) and score it on the held-out
    episodes (the last ``test_share`` of them)."""
    import torch

    from ldpd.students.networks import ActorNet

    if not 0.0 < test_share < 1.0:
        raise ImitationError(f"test_share={test_share!r}: expected a share in (0, 1)")
    if epochs < 1:
        raise ImitationError(f"epochs={epochs!r}: expected at least 1")
    n_ep = int(data["episode"].max()) + 1
    n_test = max(1, int(round(n_ep * test_share)))
    if n_ep - n_test < 1:
        raise ImitationError(f"{n_ep} episode(s): too few to hold {test_share:.0%} out; "
                             "record more")
    gen = torch.Generator().manual_seed(int(seed))
    torch.manual_seed(int(seed))
    obs = torch.as_tensor(data["obs"])
    mask = torch.as_tensor(data["mask"])
    label = torch.as_tensor(data["label"])
    test = torch.as_tensor(data["episode"] >= n_ep - n_test)
    train_ix, test_ix = (~test).nonzero().squeeze(1), test.nonzero().squeeze(1)
    net = ActorNet(tuple(obs.shape[1:]), len(ACTION_LABELS), list(hidden))
    opt = torch.optim.Adam(net.parameters(), lr=lr)

    def logits(ix):  # the students' masked categorical: forbidden actions get no mass
        return net(obs[ix]).masked_fill(~mask[ix], -1e9)

    for _ in range(int(epochs)):
        perm = train_ix[torch.randperm(len(train_ix), generator=gen)]
        for i in range(0, len(perm), batch):
            b = perm[i:i + batch]
            loss = torch.nn.functional.cross_entropy(logits(b), label[b])
            opt.zero_grad()
            loss.backward()
            opt.step()

    def score(ix) -> dict:
        with torch.no_grad():
            lg = logits(ix)
            p = torch.softmax(lg, -1)[torch.arange(len(ix)), label[ix]]
            hit = lg.argmax(-1) == label[ix]
            recall = {ACTION_LABELS[k]: float(hit[label[ix] == k].float().mean())
                      for k in range(len(ACTION_LABELS)) if bool((label[ix] == k).any())}
            return {"steps": int(len(ix)), "accuracy": float(hit.float().mean()),
                    "p_teacher": float(p.mean()),
                    "cross_entropy": float(torch.nn.functional.cross_entropy(lg, label[ix])),
                    "recall": recall}

    shares = np.bincount(data["label"], minlength=len(ACTION_LABELS)) / len(data["label"])
    return {"episodes": n_ep, "test_episodes": n_test, "steps": int(len(label)),
            "action_shares": {ACTION_LABELS[k]: float(s) for k, s in enumerate(shares)},
            "majority": float(shares.max()), "epochs": int(epochs), "seed": int(seed),
            "train": score(train_ix), "test": score(test_ix)}


def report(r: dict) -> str:
    shares = ", ".join(f"{k} {v:.1%}" for k, v in r["action_shares"].items())
    lines = [f"{r['steps']} CAV-steps in {r['episodes']} episodes ({r['test_episodes']} held out); "
             f"the teacher's actions: {shares}",
             f"always the most frequent action: accuracy {r['majority']:.1%}",
             f"{'':<6} {'steps':>7} {'accuracy':>9} {'p(teacher)':>11} {'cross-entropy':>14}"]
    for part in ("train", "test"):
        s = r[part]
        lines.append(f"{part:<6} {s['steps']:>7} {s['accuracy']:>9.1%} {s['p_teacher']:>11.3f} "
                     f"{s['cross_entropy']:>14.3f}")
    lines.append("test recall per teacher action: "
                 + ", ".join(f"{k} {v:.1%}" for k, v in r["test"]["recall"].items()))
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog=f"python -m {PROG}", description=__doc__.split("\n\n")[0])
    p.add_argument("path", nargs="+", help="run dir(s) with mcap/ recordings of the teacher")
    p.add_argument("--epochs", type=int, default=30, help="passes over the training steps (30)")
    p.add_argument("--test-share", type=float, default=0.2,
                   help="share of the episodes held out (0.2, the last ones)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", action="store_true")
    a = p.parse_args(argv)
    try:
        r = fit(labelled_steps(a.path), epochs=a.epochs, test_share=a.test_share, seed=a.seed)
    except (ImitationError, RecordError, FileNotFoundError) as e:
        print(f"{PROG}: error: {e}", file=sys.stderr)
        return 2
    print(json.dumps(r) if a.json else report(r))
    return 0


if __name__ == "__main__":
    sys.exit(main())
