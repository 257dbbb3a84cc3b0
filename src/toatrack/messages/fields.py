"""What the wire is made of, below the messages: the schema version, key prefix and
limits, the message kinds and their Zenoh encodings, the drop reasons and `InvalidMessage`,
and the field types with their constraints (finite numbers, vectors, covariances, entity
ids, epoch bounds). Its own module so that the keys, the message Structs and the codec
all build on it without importing one another.
"""

from __future__ import annotations

import re
import sys
from typing import Annotated, get_args

from msgspec import Meta

from .. import model

SCHEMA_VERSION = 1
PREFIX = "toatrack"
RUN_ID_RE = re.compile(r"^[A-Za-z0-9-]{1,64}$")
MAX_EPOCH = 2**31  # epochs on the wire are 0 <= epoch < MAX_EPOCH
# a consumer drops (reason "epoch-out-of-window") a message more than this many epochs
# ahead of the one it expects next: one spoofed epoch must not make it loop, or close
# (and estimate) thousands of empty epochs
EPOCH_WINDOW = 64
# payloads above this are dropped ("too-large") before decoding (a flood of 5 MB ones cost
# each subscriber ~50 MiB). The largest real message is an Estimate: 12 KB for a 1000-anchor,
# 3-mobile, 3-D run with every anchor missing and every optional field; 67 KB when instead
# every anchor misses 3 of its 4 emitters (fusion lists the pairs in `detail`).
# tests/test_messages.py builds both.
MAX_PAYLOAD_BYTES = 128 * 1024
# a covariance may be asymmetric by this much of its largest entry (rounding in a filter)
COV_SYMMETRY_RTOL = 1e-6

# message kinds (also the key "kind" used in summary.json `messages`)
EMISSION = "truth"
TOA = "toa"
ESTIMATE = "estimate"
COMMAND = "cmd"
STATE = "state"  # fusion's track state (what a restarted fusion resumes from)
KINDS = (EMISSION, TOA, ESTIMATE, COMMAND, STATE)

# the payload's Zenoh encoding: the IANA media type of msgpack (zenoh 1.10 predefines none)
# with a schema suffix naming the message kind (or "health") and the schema version
MSGPACK_MIME = "application/vnd.msgpack"
ENCODINGS = {kind: f"{MSGPACK_MIME};toatrack.{kind}.v{SCHEMA_VERSION}"
             for kind in (*KINDS, "health")}


# every reason a message is dropped with (summary.json `reasons`, the README's list)
REASONS = ("not-msgpack", "not-a-map", "missing-field", "wrong-type", "not-finite",
           "wrong-dimension", "unknown-version", "wrong-run", "bad-value", "bad-key",
           "key-mismatch", "too-large", "wrong-encoding", "epoch-out-of-window",
           "duplicate-id", "handler-error", "record-error",
           "undecodable")  # the last: a bug, never seen


class InvalidMessage(ValueError):
    """A payload or key that must be dropped; `reason` is one of `REASONS`."""

    def __init__(self, reason: str, detail: str = ""):
        self.reason = reason
        self.detail = detail
        super().__init__(f"{reason}: {detail}" if detail else reason)


def valid_run_id(run: str) -> bool:
    return bool(RUN_ID_RE.match(run or ""))


# --------------------------------------------------------------------------- field types

_FLOAT_MAX = sys.float_info.max
Finite = Annotated[float, Meta(ge=-_FLOAT_MAX, le=_FLOAT_MAX,
                               description="a finite number (NaN and infinities are refused)")]
Vector = Annotated[list[Finite], Meta(
    min_length=2, max_length=3,
    description="m = 2 or 3 finite numbers, m the run's dimension (metres, m/s)")]
Covariance = Annotated[list[Vector], Meta(
    min_length=2, max_length=3,
    description=f"m x m covariance (m^2), row by row: symmetric to {COV_SYMMETRY_RTOL:g} of "
                "its largest entry, non-negative diagonal")]
JointCovariance = Annotated[list[Annotated[list[Finite], Meta(min_length=4, max_length=6)]], Meta(
    min_length=4, max_length=6,
    description="2m x 2m covariance of [position, velocity] (m^2, m^2/s, m^2/s^2), row by "
                f"row: symmetric to {COV_SYMMETRY_RTOL:g} of its largest entry, non-negative "
                "diagonal")]
Count = Annotated[int, Meta(ge=0)]
RunId = Annotated[str, Meta(pattern=RUN_ID_RE.pattern)]
Epoch = Annotated[int, Meta(ge=0, lt=MAX_EPOCH)]
EmitterId = Annotated[str, Meta(pattern=r"^(target|mobile)/[0-9]+$",
                                description='"target/<index>" or "mobile/<index>"')]
ReceiverId = Annotated[str, Meta(pattern=r"^(anchor|mobile)/[0-9]+$",
                                 description='"anchor/<index>" or "mobile/<index>"')]
TargetId = Annotated[str, Meta(pattern=r"^target/[0-9]+$", description='"target/<index>"')]
MobileId = Annotated[str, Meta(pattern=r"^mobile/[0-9]+$", description='"mobile/<index>"')]
Status = model.EstimateStatus
Mode = model.NavigationMode
Sent = Annotated[Finite, Meta(description="the sender's wall clock when it published, "
                                          "seconds since the Unix epoch; required on the "
                                          "wire (0 = never stamped, refused)")]
STATUSES = get_args(Status)
MODES = get_args(Mode)
