"""An OpenIGTLink client in a process of its own (pyigtl's, as a Slicer stand-in): connects,
listens for SECONDS, and prints what it received as JSON — per device name the number of distinct
messages (by timestamp), the last matrix or string, and the message type.

    python -m tests.integration.igtl_client HOST PORT SECONDS
"""

from __future__ import annotations

import json
import sys
import time

import pyigtl


def main() -> None:
    host, port, seconds = sys.argv[1], int(sys.argv[2]), float(sys.argv[3])
    client = pyigtl.OpenIGTLinkClient(host, port)
    seen: dict[str, dict] = {}
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        for message in client.get_latest_messages():
            entry = seen.setdefault(message.device_name, {"type": message.message_type, "stamps": set()})
            entry["stamps"].add(round(message.timestamp, 6))
            if message.message_type == "TRANSFORM":
                entry["last"] = message.matrix.tolist()
            elif message.message_type == "STRING":
                entry["last"] = message.string
        time.sleep(0.002)
    connected = client.is_connected()
    client.stop()
    print(json.dumps({"connected": connected, "devices": {name: {"type": e["type"], "count": len(e["stamps"]),
                                                                 "last": e.get("last")} for name, e in seen.items()}}))


if __name__ == "__main__":
    main()
