"""Replay recorded episodes without the simulator.

    python -m ldpd.replay RUN_DIR_OR_FILE                       # table of episodes
    python -m ldpd.replay PATH --episode K                       # one episode's summary
    python -m ldpd.replay PATH --episode K --out ep.mp4          # video (.mp4 or .gif)
    python -m ldpd.replay PATH --episode K --frame 12 --out f.png  # one frame (index, or 2.4s)
    python -m ldpd.replay FILE.mcap.part --recover [--out X.mcap]
    python -m ldpd.replay RUN_DIR... --crashes [--phase final]   # where and how episodes crashed
    python -m ldpd.replay RUN_DIR... --reward-terms              # eq. 2's terms per episode

Errors print one line (``ldpd.replay: error: ...``) and exit with status 2.
Set LDPD_DEBUG=1 to get the traceback instead.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import sys
from pathlib import Path

from ldpd.record import list_episodes, load_episode, recover
from ldpd.record.errors import RecordError
from ldpd.record.reader import _ranges, resolve_files
from ldpd.record.render import write_frame, write_video

PROG = "ldpd.replay"


class _Error(Exception):
    pass


class _Parser(argparse.ArgumentParser):
    def error(self, message: str):  # one line, like every other error of this tool
        self.exit(2, f"{PROG}: error: {message} (see --help)\n")


def _parser() -> argparse.ArgumentParser:
    p = _Parser(prog="python -m ldpd.replay", description=__doc__.split("\n\n")[0],
                formatter_class=argparse.RawDescriptionHelpFormatter,
                epilog="\n".join(__doc__.split("\n")[2:9]))
    p.add_argument("path", nargs="+", help="run dir (with mcap/), an mcap dir, or one "
                                           ".mcap/.mcap.part file (several only with --crashes or "
                                           "--reward-terms)")
    p.add_argument("--episode", "-e", type=int, help="episode index")
    p.add_argument("--out", "-o", help="output: .mp4/.gif (video), .png (frame), "
                                       "or the recovered .mcap with --recover")
    p.add_argument("--frame", "-f", help="frame to draw into --out .png: an index (12, -1) or "
                                         "a sim time in seconds (2.4 or 2.4s); default last")
    p.add_argument("--fps", type=float, default=5.0, help="video frames per second (5)")
    p.add_argument("--width", type=int, default=1280, help="image width in pixels (1280)")
    p.add_argument("--camera", choices=("follow", "full"), default="follow",
                   help="follow the CAVs with a --window metres view, or the whole road")
    p.add_argument("--window", type=float, default=200.0, help="follow view width, m (200)")
    p.add_argument("--recover", action="store_true",
                   help="rewrite a cut file as a finished, indexed .mcap (default output: "
                        "<stem>.recovered.mcap next to it; a dir: every .mcap.part in it)")
    p.add_argument("--crashes", action="store_true",
                   help="classify every recorded collision (merge, lane change, rear-end, "
                        "obstacle; who; where): see ldpd.crashes")
    p.add_argument("--reward-terms", action="store_true",
                   help="split each episode's reward into eq. 2's speed, headway, merge and "
                        "collision terms, mean per episode: see ldpd.reward_terms")
    p.add_argument("--phase", help="with --crashes or --reward-terms: only episodes of this "
                                   "phase (train, eval, final)")
    p.add_argument("--json", action="store_true", help="print the listing/summary as JSON")
    return p


def _parse_frame(s: str | None):
    if s is None:
        return -1
    s = s.strip()
    if re.fullmatch(r"[+-]?\d+", s):
        return int(s)
    m = re.fullmatch(r"([+-]?(?:\d+\.?\d*|\.\d+))s?", s)
    if m and (s.endswith("s") or "." in s):
        return float(m.group(1))
    raise _Error(f"--frame {s!r}: expected a frame index (12, -1) or seconds (2.4, 2.4s)")


def _fmt(x, nd=2):
    if x is None:
        return "-"
    if isinstance(x, float):
        return f"{x:.{nd}f}"
    return str(x)


def _table(infos) -> str:
    cols = [("episode", "ep"), ("phase", "phase"), ("seed", "seed"), ("scenario", "scen"),
            ("density", "density"), ("cav", "cav"), ("hv", "hv"), ("steps", "steps"),
            ("reward", "reward"), ("outcome", "outcome"), ("collisions", "coll"),
            ("teacher_corrections", "corr"), ("file", "file")]
    rows = []
    for i in infos:
        m = i.meta or {}
        rows.append({"episode": i.episode, "phase": m.get("phase"), "seed": m.get("seed"),
                     "scenario": m.get("scenario"), "density": m.get("density"),
                     "cav": m.get("n_cav"), "hv": m.get("n_hv"), "steps": i.steps,
                     "reward": i.reward, "outcome": i.outcome, "collisions": i.collisions,
                     "teacher_corrections": i.teacher_corrections,
                     "file": Path(i.file).name})
    cells = [[h for _, h in cols]] + [[_fmt(r[k]) for k, _ in cols] for r in rows]
    widths = [max(len(c[j]) for c in cells) for j in range(len(cols))]
    lines = []
    for n, c in enumerate(cells):
        lines.append("  ".join(v.rjust(w) if j < len(cols) - 1 and n and _num(v) else v.ljust(w)
                               for j, (v, w) in enumerate(zip(c, widths))).rstrip())
    return "\n".join(lines)


def _num(v: str) -> bool:
    return bool(re.fullmatch(r"[-+]?\d+(\.\d+)?", v))


def _pick_episode(path, episode):
    if episode is not None:
        return episode
    infos = list_episodes(path)
    eps = sorted({i.episode for i in infos})
    if len(eps) == 1:
        return eps[0]
    raise _Error(f"--episode is required: {path} holds episodes {_ranges(eps)}")


def _run(a) -> int:
    pooled = a.crashes or a.reward_terms
    if len(a.path) > 1 and not pooled:
        raise _Error(f"{len(a.path)} paths: only --crashes and --reward-terms read several "
                     "(one run per seed)")
    if sum((a.recover, a.crashes, a.reward_terms)) > 1:
        raise _Error("--recover, --crashes and --reward-terms: one at a time")
    path = a.path[0]
    if a.recover:
        if a.episode is not None or a.frame is not None:
            raise _Error("--recover takes no --episode/--frame")
        p = Path(path)
        if p.is_dir():
            if a.out:
                raise _Error("--out with --recover needs one input file, not a directory")

            parts = [f for f in resolve_files(p) if f.name.endswith(".mcap.part")]
            if not parts:
                print(f"{p}: no .mcap.part files to recover")
                return 0
            results = [recover(f) for f in parts]
        else:
            results = [recover(p, a.out)]
        for r in results:
            if a.json:
                print(json.dumps(r))
            else:
                print(f"recovered {r['path']}: {r['episodes']} episode(s), {r['incomplete']} "
                      f"incomplete, {r['messages']} messages"
                      + (" (input was cut)" if r["truncated"] else ""))
        return 0

    if a.phase is not None and not pooled:
        raise _Error("--phase goes with --crashes or --reward-terms")
    if a.crashes:
        return _crashes(a)
    if a.reward_terms:
        return _reward_terms(a)
    if a.out is None:
        if a.frame is not None:
            raise _Error("--frame needs --out FILE.png")
        if a.episode is None:
            infos = list_episodes(path)
            if a.json:
                print(json.dumps([i.to_dict() for i in infos], default=str))
            elif not infos:
                print(f"{path}: no episodes recorded")
            else:
                print(_table(infos))
                n_inc = sum(1 for i in infos if i.outcome == "incomplete")
                print(f"{len(infos)} episode(s)" + (f", {n_inc} incomplete" if n_inc else ""))
            return 0
        ep = load_episode(path, a.episode)
        info = ep["info"].to_dict()
        info["steps"] = len(ep["frames"])
        out = {"info": info, "metrics": ep["metrics"], "config": ep["config"]}
        print(json.dumps(out, indent=None if a.json else 1, default=str))
        return 0

    out = Path(a.out)
    ext = out.suffix.lower()
    if ext not in (".mp4", ".gif", ".png"):
        raise _Error(f"--out {a.out}: use .mp4 or .gif (video) or .png (one frame)")
    if a.frame is not None and ext != ".png":
        raise _Error("--frame draws one image: use --out FILE.png")
    if not out.parent.exists():
        raise _Error(f"--out {a.out}: directory {out.parent} does not exist")
    episode = _pick_episode(path, a.episode)
    ep = load_episode(path, episode)

    kw = dict(width=a.width, camera=a.camera, window=a.window)
    if ext == ".png":
        write_frame(ep, out, _parse_frame(a.frame), **kw)
        print(f"wrote {out} (episode {episode})")
    else:
        write_video(ep, out, fps=a.fps, **kw)
        print(f"wrote {out}: episode {episode}, {len(ep['frames'])} frames at {a.fps:g} fps")
    return 0


def _pooled(a, what: str):
    """The finished episodes of every path of ``a`` (several runs, e.g. one per seed,
    pooled), with ``--phase`` and ``--episode``: ``(name, info)``, the name ``k:e`` (the k-th
    path's episode e) when there are several paths."""
    if a.out is not None or a.frame is not None:
        raise _Error(f"{what} prints a table: it takes no --out/--frame")
    for k, path in enumerate(a.path):
        infos = list_episodes(path)
        phases = sorted({str(i.meta.get("phase")) for i in infos})
        if a.phase is not None and a.phase not in phases:
            raise _Error(f"--phase {a.phase}: {path} has phases {', '.join(phases) or 'none'}")
        infos = [i for i in infos if a.episode is None or i.episode == a.episode]
        if a.episode is not None and not infos:
            raise _Error(f"--episode {a.episode}: not in {path}")
        for info in infos:
            if a.phase is not None and info.meta.get("phase") != a.phase:
                continue
            if info.outcome == "incomplete":
                continue  # a cut episode's last frame is not its end
            yield (info.episode if len(a.path) == 1 else f"{k}:{info.episode}"), info


def _crashes(a) -> int:
    from ldpd.crashes import crash_table, episode_crashes

    done = [(name, episode_crashes(load_episode(info.file, info.episode))
             if info.outcome == "collision" else [])
            for name, info in _pooled(a, "--crashes")]
    if a.json:
        print(json.dumps([{"episode": e, "crashes": cs} for e, cs in done]))
    else:
        print(crash_table(done))
    return 0


def _reward_terms(a) -> int:
    from ldpd.reward_terms import episode_terms, terms_table

    done = []
    for name, info in _pooled(a, "--reward-terms"):
        try:
            done.append((name, episode_terms(load_episode(info.file, info.episode))))
        except (ValueError, KeyError) as e:
            raise _Error(f"{info.file}: episode {info.episode}: {e}") from None
    if a.json:
        print(json.dumps([{"episode": e, **t} for e, t in done]))
    else:
        label = ", ".join(a.path) if len(a.path) <= 3 else f"{len(a.path)} runs"
        print(terms_table([(label, [t for _, t in done])]))
    return 0


def main(argv: list[str] | None = None) -> int:
    a = _parser().parse_args(argv)
    try:
        return _run(a)
    except BrokenPipeError:
        try:
            sys.stdout = open(os.devnull, "w")
        except OSError:
            pass
        return 0
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted", file=sys.stderr)
        return 130
    except Exception as e:  # one line, no traceback (LDPD_DEBUG=1 shows it)
        if os.environ.get("LDPD_DEBUG"):
            raise

        if isinstance(e, (RecordError, _Error)):
            msg = str(e)
        elif isinstance(e, OSError):
            msg = f"{e.filename or ''}: {e.strerror}" if e.strerror else str(e)
        else:
            msg = f"{type(e).__name__}: {e}"
        print(f"{PROG}: error: {' '.join(msg.split())}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
