"""``python -m ldpd.bench``: run the benchmark sections (see the package docstring)."""

from __future__ import annotations

import argparse
import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

from . import SECTIONS  # noqa: E402
from . import env, train, learner, batched, teacher, population  # noqa: E402,F401,I001  (each registers its sections, in this order)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(prog="python -m ldpd.bench")
    p.add_argument("--section", default=",".join(SECTIONS),
                   help=f"comma-separated, of: {', '.join(SECTIONS)}")
    p.add_argument("--steps", type=int, default=1500, help="decision steps per measurement")
    p.add_argument("--population-k", default="1,12", help="population sizes (section population)")
    p.add_argument("--episodes", type=int, default=160, help="episodes per run (section population)")
    args = p.parse_args(argv)
    for name in args.section.split(","):
        if name not in SECTIONS:
            p.error(f"unknown section {name!r}; allowed: {', '.join(SECTIONS)}")
        SECTIONS[name](args)
        print()


if __name__ == "__main__":
    main()
