"""Where and how recorded episodes crashed (``python -m ldpd.replay RUN --crashes``).

Each collision is read from a recorded episode alone: the vehicles that became crashed in a
frame are paired by footprint (both vehicles of a collision are marked, the obstacle at the
merge lane's end is not a vehicle), and each collision is classified by the lanes the two were
on one decision step before it:

| kind | what |
|---|---|
| ``merge`` | one was on the merge lane, the other on the main lane it joins |
| ``lane_change`` | on two other lanes (scenario 2's main lanes) |
| ``rear_end`` | on one lane; ``behind`` says which kind was the rear one |
| ``obstacle`` | one vehicle, on the merge lane, at its end |
| ``wreck`` | one vehicle, into a vehicle that crashed in an earlier frame |
| ``unpaired`` | one vehicle, and neither near |

Who: ``CAV-HV``, ``CAV-CAV``, ``HV-HV``; where: the lane's role (``merge lane``, ``main lane
at the merge``, ``ramp``, ``main road``) and x. This is what issue 13 needs to say why the
students crash: rear-ending a slower HV, being rear-ended while braking, or a merge into a gap
that was not there.
"""

from __future__ import annotations

import numpy as np

from ldpd.envs.scene import CAV
from ldpd.record.errors import RecordError

#: the vehicle fields of a frame this reads (``Scene.frame()`` writes them all)
FIELDS = ("id", "kind", "x", "y", "speed", "length", "width", "lane", "crashed")
#: slack beyond touching footprints for pairing two vehicles crashed in the same frame (m): a
#: frame is 1/5 s after the contact, and both may have moved apart by the impact
PAIR_SLACK = (3.0, 2.0)


def _role(lane: str, x: float, road: dict, ramp: set) -> str:
    if lane == road.get("merge_lane"):
        return "merge lane"
    if lane == road.get("conflict_lane"):
        return "main lane at the merge"
    if lane in ramp:  # the other lanes no vehicle may change out of
        return "ramp"
    if x > float(road.get("length", np.inf)):
        return "past the road's end"
    return "main road"


def _who(kind, i, j=None) -> str:
    names = sorted("CAV" if kind[k] == CAV else "HV" for k in ([i] if j is None else [i, j]))
    return "-".join(names)


def episode_crashes(ep: dict) -> list[dict]:
    """The collisions of one loaded episode (``ldpd.record.load_episode``), in frame order:
    ``{"step", "kind", "who", "behind", "where", "x", "speed", "ids"}`` (``behind``: the kind
    of the rear vehicle of a rear-end, else None; ``speed``: the two speeds a frame before)."""
    road = ep.get("road") or {}
    ramp = {ln.get("id") for ln in road.get("lanes", []) if ln.get("forbidden")}
    for k, f in enumerate(ep["frames"]):
        missing = [n for n in FIELDS if n not in (f.get("vehicles") or {})]
        if missing:
            raise RecordError(f"{ep.get('file', 'recording')}: episode {ep.get('episode')}, "
                              f"frame {k} has no vehicle field {', '.join(missing)}: "
                              "ldpd.crashes needs " + ", ".join(FIELDS))
    zone_end = float((road.get("merge_zone") or [0.0, np.inf])[1])
    out = []
    frames = ep["frames"]
    for k in range(1, len(frames)):
        prev, v = frames[k - 1]["vehicles"], frames[k]["vehicles"]
        ids_prev = {int(i): n for n, i in enumerate(prev["id"])}
        crashed = np.asarray(v["crashed"], dtype=bool)
        was = [ids_prev.get(int(i)) for i in v["id"]]  # each row's row a frame before
        new = [n for n in np.flatnonzero(crashed)
               if not (was[n] is not None and bool(prev["crashed"][was[n]]))]
        x, y = np.asarray(v["x"], float), np.asarray(v["y"], float)
        length, width = np.asarray(v["length"], float), np.asarray(v["width"], float)
        kind = np.asarray(v["kind"])

        def at_obstacle(i) -> bool:  # on the merge lane (now or a frame before), at its end
            before = prev["lane"][was[i]] if was[i] is not None else None
            return road.get("merge_lane") in (before, v["lane"][i]) and x[i] >= zone_end - length[i]

        def touch(i, j) -> bool:  # footprints within the slack of each other
            return (abs(x[i] - x[j]) <= (length[i] + length[j]) / 2 + PAIR_SLACK[0]
                    and abs(y[i] - y[j]) <= (width[i] + width[j]) / 2 + PAIR_SLACK[1])

        # pair the newly crashed vehicles, nearest first
        cand = [(float(np.hypot(x[i] - x[j], y[i] - y[j])), i, j)
                for a, i in enumerate(new) for j in new[a + 1:] if touch(i, j)]
        used: set = set()
        events = []
        for _, i, j in sorted(cand):
            if i in used or j in used:
                continue
            used |= {i, j}
            events.append((i, j))
        # a vehicle crashed alone: into the obstacle, else into a wreck of an earlier frame
        old = [n for n in np.flatnonzero(crashed) if n not in new]
        for i in (n for n in new if n not in used):
            near = [] if at_obstacle(i) else [n for n in old if touch(i, n)]
            events.append((i, min(near, key=lambda n: abs(x[i] - x[n])) if near else None))
        for i, j in sorted(events, key=lambda e: x[e[0]]):
            before = [was[n] for n in (i, j) if n is not None]
            lanes = [prev["lane"][p] if p is not None else v["lane"][n]
                     for p, n in zip(before, (i, j))]
            speeds = [float(prev["speed"][p]) if p is not None else float(v["speed"][n])
                      for p, n in zip(before, (i, j))]
            behind = None
            if j is not None and j in old:  # the other crashed earlier, and stands there
                kind_ = "wreck"
                where = _role(lanes[0], float(x[i]), road, ramp)
            elif j is None:
                kind_ = "obstacle" if at_obstacle(i) else "unpaired"
                where = _role(lanes[0], float(x[i]), road, ramp)
            else:
                if lanes[0] == lanes[1]:
                    kind_ = "rear_end"
                    rear = i if x[i] < x[j] else j
                    behind = "CAV" if kind[rear] == CAV else "HV"
                elif road.get("merge_lane") in lanes:
                    kind_ = "merge"
                else:
                    kind_ = "lane_change"
                roles = [_role(ln, float(x[n]), road, ramp) for ln, n in zip(lanes, (i, j))]
                where = " / ".join(sorted(set(roles)))
            out.append({"step": int(frames[k]["step"]), "kind": kind_, "who": _who(kind, i, j),
                        "behind": behind, "where": where,
                        "x": round(float(np.mean([x[n] for n in (i, j) if n is not None])), 1),
                        "speed": [round(s, 1) for s in speeds],
                        "ids": [int(v["id"][n]) for n in (i, j) if n is not None]})
    return out


def crash_table(episodes: list[tuple[int, list[dict]]]) -> str:
    """Counts of the collisions of ``(episode, crashes)`` pairs by kind, who and where, then
    one line per collision; every share is of the collisions listed."""
    rows = [(e, c) for e, cs in episodes for c in cs]
    n_ep = len(episodes)
    n_crash_ep = sum(1 for _, cs in episodes if cs)
    lines = [f"{n_ep} episode(s), {n_crash_ep} with a collision, {len(rows)} collision(s)"]
    if not rows:
        return lines[0]
    groups: dict[tuple, list] = {}
    for _, c in rows:
        kind = c["kind"] + (f" ({c['behind']} behind)" if c["behind"] else "")
        key = (kind, c["who"], c["where"])
        groups.setdefault(key, []).append(c)
    lines += ["", f"{'kind':<22} {'who':<8} {'where':<34} {'n':>3} {'share':>6} {'mean x':>7} "
                  f"{'mean step':>9}"]
    for key, cs in sorted(groups.items(), key=lambda kv: (-len(kv[1]), kv[0])):
        lines.append(f"{key[0]:<22} {key[1]:<8} {key[2]:<34} {len(cs):>3} "
                     f"{len(cs) / len(rows):>6.0%} {np.mean([c['x'] for c in cs]):>7.1f} "
                     f"{np.mean([c['step'] for c in cs]):>9.1f}")
    lines += ["", f"{'ep':>6} {'step':>4}  {'kind':<10} {'who':<8} {'behind':<6} {'x':>6}  "
                  "speeds  where"]
    for e, c in rows:
        speeds = "/".join(f"{s:.1f}" for s in c["speed"])
        lines.append(f"{e:>6} {c['step']:>4}  {c['kind']:<10} {c['who']:<8} "
                     f"{c['behind'] or '-':<6} {c['x']:>6.1f}  {speeds}  {c['where']}")
    return "\n".join(lines)
