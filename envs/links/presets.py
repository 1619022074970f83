"""Named link presets: the default WiFi uplink and a shared cellular-like uplink.

Both are ordinary specs (see :mod:`.spec`); a user selects one by name (``network="wifi"``) and
may override any parameter (``network={name="wifi", compute_seconds=0.05}``).

* ``wifi``: an uncongested WiFi uplink calibrated to the paper's LIDAR measurement (Chinchali et
  al., RSS 2019, sec. II-C): streaming 426 KB scans at 10 Hz over it receives about 3.9 Hz and
  16.4 Mbit/s on the wire (16.4 Mbit/s / 3.92 Hz = 523 KB per message, hence the wire overhead
  1.23). Markov-modulated around 24 Mbit/s, within the 5-100 Mbit/s WiFi often attains.
* ``cellular``: four robots sharing a cellular-like uplink of a few Mbit/s (cellular uplinks
  carry 1-10 Mbit/s shared across users, ibid.), the three others streaming half of the time in
  spells of about a second, with Gilbert-Elliott burst losses of about 4% (typical
  p 0.005-0.05, r 0.3-0.6 give 1-5%: Hasslinger and Hohlfeld, MMB 2008) and a longer downlink
  latency.
"""

from __future__ import annotations

from typing import Any

__all__ = ["PRESETS", "WIFI", "CELLULAR"]

#: The default WiFi uplink (see the module docstring for its calibration).
WIFI: dict[str, Any] = {
    "name": "markov",
    "levels": [16.0, 24.0, 32.0],
    "stay": 0.95,
    "sigma": 0.15,
    "jump": "uniform",
    "overhead": 1.23,
    "compute_seconds": 0.02,
    "downlink_seconds": 0.01,
    "timeout_steps": 3,
    "loss": None,
}

#: Four robots on a shared cellular-like uplink with burst losses.
CELLULAR: dict[str, Any] = {
    "name": "shared",
    "robots": 4,
    "active": 0.5,
    "burst_steps": 10.0,
    "demand_mbps": None,
    "uplink": {"name": "markov", "levels": [4.0, 8.0, 12.0], "stay": 0.95, "sigma": 0.25, "jump": "uniform"},
    "overhead": 1.23,
    "compute_seconds": 0.02,
    "downlink_seconds": 0.05,
    "timeout_steps": 5,
    "loss": {"name": "gilbert-elliott", "p": 0.02, "r": 0.4, "loss_good": 0.0, "loss_bad": 0.8},
}

#: Presets by name.
PRESETS: dict[str, dict[str, Any]] = {"wifi": WIFI, "cellular": CELLULAR}
