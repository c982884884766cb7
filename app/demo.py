"""``make demo``: the headless main job on the simulated bench."""

from __future__ import annotations

import sys


def main() -> int:
    print("polarfuse demo: nothing to run yet", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
