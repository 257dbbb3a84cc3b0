"""Wire messages of the distributed system (design.md §2-§3): key expressions, msgpack
encoding, validation, and a counter for what gets dropped.

Each message is a `msgspec.Struct` written once: its fields, types, constraints and docs
are the schema. msgspec's msgpack decoder checks types, presence, finite numbers, vector
lengths, entity-id patterns, epoch bounds and known values in C; what one field cannot say
(the run's dimension, an anchor Toa carries its position and a mobile one none, a
covariance is symmetric) is `_check`ed after decoding. `decode` returns a typed message or
raises `InvalidMessage` with a short machine-readable `reason` (msgspec's error text, with
the field path, is its `detail`); the caller hands that to a `DropCounter`, which counts it
and logs the first occurrence of each (kind, reason) so a flood of garbage cannot flood the
logs. Nothing here imports Zenoh: it is all testable on bytes.

The parts: `fields` (limits, kinds, encodings, drop reasons, `InvalidMessage`, the field
types), `keys` (key builders and parsing), `structs` (the message Structs and their
checks), `codec` (encode, decode, the drop reason of a bad payload), `drops` (the
`DropCounter`). Everything is re-exported here: `from toatrack import messages;
messages.decode(...)`.
"""

from msgspec import UNSET

from .. import model
from .codec import (
    _AT,
    _DECODERS,
    _ENCODER,
    _NOT_FINITE,
    _check_msgpack,
    _default,
    _reason,
    decode,
    decode_sample,
    encode,
    out_of_window,
    pack,
    unpack,
)
from .drops import DropCounter, log
from .fields import (
    _FLOAT_MAX,
    COMMAND,
    COV_SYMMETRY_RTOL,
    EMISSION,
    ENCODINGS,
    EPOCH_WINDOW,
    ESTIMATE,
    KINDS,
    MAX_EPOCH,
    MAX_PAYLOAD_BYTES,
    MODES,
    MSGPACK_MIME,
    PREFIX,
    REASONS,
    RUN_ID_RE,
    SCHEMA_VERSION,
    STATE,
    STATUSES,
    TOA,
    Count,
    Covariance,
    EmitterId,
    Epoch,
    Finite,
    InvalidMessage,
    JointCovariance,
    MobileId,
    Mode,
    ReceiverId,
    RunId,
    Sent,
    Status,
    TargetId,
    Vector,
    valid_run_id,
)
from .keys import STOPPING, Keys, ParsedKey, _entity, announced_stop, kind_of_key, parse_key
from .structs import (
    _SHAPED,
    _T,
    MESSAGE_TYPES,
    CommandMsg,
    Emission,
    EstimateMsg,
    Message,
    Toa,
    TrackStateMsg,
    _check_covariance,
    _floats,
    _label,
    _matrix,
    _Message,
    _present,
    _shaped_fields,
    _Unversioned,
)

__all__ = [
    "COMMAND", "COV_SYMMETRY_RTOL", "EMISSION", "ENCODINGS", "EPOCH_WINDOW", "ESTIMATE",
    "KINDS", "MAX_EPOCH", "MAX_PAYLOAD_BYTES", "MESSAGE_TYPES", "MODES", "MSGPACK_MIME",
    "PREFIX", "REASONS", "RUN_ID_RE", "SCHEMA_VERSION", "STATE", "STATUSES", "STOPPING", "TOA",
    "UNSET", "_AT", "_DECODERS", "_ENCODER", "_FLOAT_MAX", "_NOT_FINITE", "_SHAPED", "_T",
    "CommandMsg", "Count", "Covariance", "DropCounter", "Emission", "EmitterId", "Epoch",
    "EstimateMsg", "Finite", "InvalidMessage", "JointCovariance", "Keys", "Message",
    "MobileId", "Mode", "ParsedKey", "ReceiverId", "RunId", "Sent", "Status", "TargetId",
    "Toa", "TrackStateMsg", "Vector", "_Message", "_Unversioned", "_check_covariance",
    "_check_msgpack", "_default", "_entity", "_floats", "_label", "_matrix", "_present",
    "_reason", "_shaped_fields", "announced_stop", "decode", "decode_sample", "encode",
    "kind_of_key", "log", "model", "out_of_window", "pack", "parse_key", "unpack",
    "valid_run_id",
]
