"""``firmware-sim``: the SITL vehicle emulator (see issue: SITL vehicle emulator)."""

from __future__ import annotations

import sys


def main(argv: list[str] | None = None) -> int:
    print("firmware-sim: the vehicle endpoint is not built yet", file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main())
