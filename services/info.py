"""``fusepose info REC``: streams, rates, duration and gaps of a recording."""
from __future__ import annotations

import argparse
import sys

from common.wire.rec_info import summarize
from common.wire.recording import RecordingError


def main(args: argparse.Namespace) -> int:
    try:
        print(summarize(args.recording).format())
    except RecordingError as exc:
        print(f"fusepose info: {exc}", file=sys.stderr)
        return 2
    return 0
