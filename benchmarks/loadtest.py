"""Load test against a running server; the same as ``dwam loadtest`` (see service/loadtest.py)."""

import argparse
import asyncio
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from service.loadtest import add_arguments, main  # noqa: E402

if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__)
    add_arguments(ap)
    raise SystemExit(asyncio.run(main(ap.parse_args())))
