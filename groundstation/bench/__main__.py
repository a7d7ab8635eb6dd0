"""``python -m groundstation.bench NAME [options]``."""

import sys

from groundstation.bench import BENCHES, run_bench

if len(sys.argv) < 2 or sys.argv[1] in ("-h", "--help"):
    print("usage: python -m groundstation.bench NAME [options]\n")
    print("\n".join(f"  {k:<13} {v}" for k, v in BENCHES.items()))
    sys.exit(0 if len(sys.argv) >= 2 else 2)
sys.exit(run_bench(sys.argv[1], sys.argv[2:]))
