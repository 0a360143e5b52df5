"""Test helper process: join a router, declare a liveliness token, optionally put a burst.

Usage::

    python token_holder.py --connect tcp/127.0.0.1:PORT --token KEY
        [--wait-token KEY --put KEY --n N --size BYTES]

With ``--put`` it waits for the ``--wait-token`` (the receiver's promise that its subscriber
is declared), puts N messages of BYTES bytes (the first 4 bytes carry the index), prints
``done``; then it sleeps until killed (at most 60 s).
"""

import argparse
import sys
import time

from bus import Bus


def main() -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--connect", required=True)
    p.add_argument("--token", required=True)
    p.add_argument("--wait-token")
    p.add_argument("--put")
    p.add_argument("--n", type=int, default=0)
    p.add_argument("--size", type=int, default=4)
    args = p.parse_args()
    with Bus.client(args.connect, name="holder") as bus:
        bus.declare_token(args.token)
        sys.stdout.write("ready\n")
        sys.stdout.flush()
        if args.put:
            if args.wait_token and not bus.wait_for_tokens([args.wait_token], timeout=20):
                return 2
            for i in range(args.n):
                bus.put(args.put, i.to_bytes(4, "little") + bytes(args.size - 4))
            sys.stdout.write("done\n")
            sys.stdout.flush()
        time.sleep(60)
    return 0


if __name__ == "__main__":
    sys.exit(main())
