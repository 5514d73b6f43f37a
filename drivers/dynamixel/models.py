"""The MX servo models the Bento Arm uses, by the model number their control table reports.

Model numbers differ between Protocol 1.0 and MX(2.0) firmware (e-manual, Model Number).
"""

from __future__ import annotations

__all__ = ["MODEL_NAMES", "STALL_CURRENT_A"]

MODEL_NAMES = {29: "MX-28", 310: "MX-64", 320: "MX-106",
               30: "MX-28(2.0)", 311: "MX-64(2.0)", 321: "MX-106(2.0)"}
#: MX-64/106 with 2.0 firmware report current, not load: stall current at 12 V [A].
STALL_CURRENT_A = {311: 4.1, 321: 5.2}
