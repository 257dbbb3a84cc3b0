"""`toatrack replay`: a recorded flight through real Zenoh processes.

The replay process publishes the flight's TDOA pairs (pair_messages.TdoaPair on
`toatrack/<run>/tdoa/target/0`) at their log times divided by `--speed`, and the truth
(messages.Emission on `toatrack/<run>/truth/target/0`, 50 Hz); then an end marker on
`toatrack/<run>/replay/end`. Two processes it starts do the rest:

* fusion (`python -m toatrack.services.fusion.pairs`) tracks the pairs with
  `pair_fusion.PairFusionCore` (the offline tracker's batches: the same track as
  `toatrack track` when every pair arrives in order) and publishes each batch's estimate
  (pair_messages.PairEstimate); it measures each pair's latency (arrival - `sent`) and
  each estimate's (publication - the `sent` of the pair that closed its batch);
* the recorder (`python -m toatrack.services.recorder.pairs`) keeps the estimates and the
  truth and, when fusion says it is done, writes `runs/<run>/`: the recording,
  summary.png and summary.json (`toatrack runs` lists it).

The three meet on one loopback endpoint without TLS (the replay listens): a recorded
flight carries no secret and nothing else connects.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from typing import Any

from ...flights import Flight
from ...pair_fusion import replay_messages


def end_key(run: str) -> str:
    return f"toatrack/{run}/replay/end"


def ready_key(run: str, who: str) -> str:
    """Where the replay's fusion and recorder say they have subscribed."""
    return f"toatrack/{run}/replay/ready/{who}"


def done_key(run: str) -> str:
    """Where fusion says it has estimated the last batch (JSON: its counts, latencies)."""
    return f"toatrack/{run}/replay/fusion-done"


def loopback_session(endpoint: str, listen: bool = False) -> Any:
    """A peer session on the replay's one loopback endpoint, scouting off: the replay
    listens, its fusion and recorder connect."""
    import zenoh

    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps("peer"))
    conf.insert_json5("listen/endpoints" if listen else "connect/endpoints",
                      json.dumps([endpoint]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    return zenoh.open(conf)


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
