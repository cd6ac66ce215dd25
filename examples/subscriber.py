"""A navigation UI's first ringlocd client: subscribe to every camera's ring poses over Zenoh.

    python examples/subscriber.py --connect tcp/127.0.0.1:7447 [--count N]

It needs only eclipse-zenoh (1.x). Each poses message (schema ringloc.poses/1, printed by
`ringlocd schema poses`) carries the rings located in one frame pair: the needle entry point in
millimetres in the camera's optical frame, the ring axis, and how sure the pose is (``r95_mm``,
the radius that holds the true point with 95 % probability). A ring missing from a message was
not located in that frame: use the last pose only as long as your application can tolerate.
"""

from __future__ import annotations

import argparse
import json
import queue

import zenoh


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--connect", action="append", default=None, help="Zenoh endpoint, repeatable")
    p.add_argument("--count", type=int, default=0, help="stop after N messages (0: never)")
    p.add_argument("--timeout", type=float, default=30.0, help="give up after this many seconds")
    args = p.parse_args()

    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps(args.connect or ["tcp/127.0.0.1:7447"]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    inbox: queue.Queue[bytes] = queue.Queue()
    with zenoh.open(conf) as session:
        sub = session.declare_subscriber(
            "ringloc/*/poses", lambda sample: inbox.put(sample.payload.to_bytes())
        )
        seen = 0
        while args.count == 0 or seen < args.count:
            try:
                msg = json.loads(inbox.get(timeout=args.timeout))
            except queue.Empty:
                print("no poses within the timeout")
                return 1
            seen += 1
            rings = ", ".join(
                f"ring {m['id']} at ({m['entry_point_mm'][0]:.2f}, {m['entry_point_mm'][1]:.2f}, "
                f"{m['entry_point_mm'][2]:.2f}) mm, r95 {m['r95_mm']:.2f} mm"
                for m in msg["markers"]
            )
            print(f"{msg['camera_id']} frame {msg['seq']} ({msg['mode']}): {rings or 'no ring'}")
        sub.undeclare()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
