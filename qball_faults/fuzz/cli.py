"""``python -m qball_faults.fuzz``: fuzz one endpoint (e.g. a running autopilot's GCS link).
"""
from __future__ import annotations

import sys

from qball_common import cliargs as ca
from qball_faults.fuzz.corpora import ENDPOINTS, endpoint_profile
from qball_faults.fuzz.generator import generate
from qball_faults.fuzz.senders import blast

__all__ = ["main"]


def main(argv: list[str] | None = None) -> int:
    ap = ca.OneLineParser(
        prog="python -m qball_faults.fuzz",
        description="Send seeded hostile datagrams (random, valid, mutated MAVLink) to one UDP "
                    "endpoint of the stack at a bounded rate, or print what would be sent.")
    ap.add_argument("--endpoint", choices=ENDPOINTS, default="autopilot-gcs",
                    help="which endpoint's protocol and obeyed messages to use")
    ap.add_argument("--to", type=ca.host_port, default=None, help="HOST:PORT to send to")
    ap.add_argument("--count", type=ca.nonneg_int, default=100_000)
    ap.add_argument("--seed", type=ca.seed, default=0)
    ap.add_argument("--rate", type=ca.positive_float, default=5000.0, help="datagrams per second at most")
    ap.add_argument("--sysid", type=ca.int_in(1, ca.MAX_INSTANCE + 1), default=1, help="the vehicle's system id (1+instance)")
    ap.add_argument("--signed", action="store_true",
                    help="the endpoint runs MAVLink 2 signing: keep CRC-valid commands in")
    ap.add_argument("--max-len", type=ca.positive_int, default=2000)
    ap.add_argument("--max-wall", type=ca.positive_float, default=600.0, help="give up after this many s")
    args = ap.parse_args(argv)
    prof = endpoint_profile(args.endpoint, args.sysid, signed=args.signed)
    fs = generate(args.count, args.seed, prof, max_len=args.max_len)
    print(" ".join(f"{k}={v}" for k, v in fs.summary().items()))
    if args.to is None:
        return 0
    r = blast(fs.datagrams, args.to, args.rate, max_wall_s=args.max_wall)
    print(f"sent={r['sent']} errors={r['errors']} wall_s={r['wall_s']:.2f} "
          f"rate_hz={r['rate_hz']:.0f} replies={r['replies']}")
    return 0 if r["sent"] + r["errors"] == len(fs) else 1


if __name__ == "__main__":
    sys.exit(main())
