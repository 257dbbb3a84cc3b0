"""`toatrack replay`: a recorded flight through real Zenoh processes.

The replay process publishes the flight's TDOA pairs (pair_messages.TdoaPair on
`toatrack/<run>/tdoa/target/0`) at their log times divided by `--speed`, and the truth
(messages.Emission on `toatrack/<run>/truth/target/0`, 50 Hz); then an end marker on
`toatrack/<run>/replay/end`. The sink process (`python -m toatrack.services.replay.sink`)
subscribes, tracks the pairs with `pair_fusion.PairFusionCore` (the offline tracker's
batches: the same track as `toatrack track` when every pair arrives in order), measures
the latency of each pair (receive wall time - `sent`) and of each estimate (its batch's
last pair's `sent` to the estimate), and at the end writes `runs/<run>/`: the recording,
summary.png and summary.json (`toatrack runs` lists it).

Until fusion and the recorder take the `tdoa` kind (their branches own them), the sink
stands for both, and the two processes meet on a loopback endpoint without TLS.
"""

from __future__ import annotations

import time
from collections.abc import Callable

from ...flights import Flight
from ...pair_fusion import replay_messages


def end_key(run: str) -> str:
    return f"toatrack/{run}/replay/end"


def truth_key(run: str) -> str:
    return f"toatrack/{run}/truth/target/0"


def publish(flight: Flight, run: str, start: float, speed: float,
            put: Callable[[str, object, float], None],
            clock: Callable[[], float] = time.time,
            sleep: Callable[[float], None] = time.sleep) -> int:
    """Send every message at its offset / speed from now: put(kind, message, sent);
    returns the number of pairs sent."""
    t0 = clock()
    n = 0
    for off, kind, msg in replay_messages(flight, run, start, speed, sent0=t0):
        wait = t0 + off - clock()
        if wait > 0:
            sleep(wait)
        sent = clock()
        msg.sent = sent
        put(kind, msg, sent)
        n += kind == "tdoa"
    return n
