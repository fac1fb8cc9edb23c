"""Write the golden files from golden_cases.py.  Run by hand, only when a packet changes on purpose.

    .venv/bin/python tests/firmware_sim/mavlink/make_golden.py

Then review the diff of golden/*.hex: every changed byte must be explained.  The tests never
write these files; they only compare.
"""

from __future__ import annotations

import sys
from pathlib import Path

here = Path(__file__).resolve().parent
sys.path.insert(0, str(here.parents[2]))

from firmware_sim.mavlink import packets as pk  # noqa: E402
from tests.firmware_sim.mavlink.golden_cases import CASES  # noqa: E402

for name, (header, build) in CASES.items():
    (here / "golden" / f"{name}.hex").write_text(pk.encode(build(), header).hex() + "\n")
    print(name)

# the signed frame of test_mavlink_signing.py: a heartbeat signed with key 0..31, link 1
from firmware_sim.mavlink.signing import sign_frame  # noqa: E402

frame = pk.encode(pk.build_heartbeat_companion(), pk.LinkHeader(245, 191, 3))
signed = sign_frame(frame, bytes(range(32)), 1, 0x0000_1234_5678)
(here / "golden_signing" / "heartbeat_signed.hex").write_text(signed.hex() + "\n")
print("golden_signing/heartbeat_signed")
