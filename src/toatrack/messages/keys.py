"""Key expressions (design.md §2): the builders of one run's keys (`Keys`), and the
parser every subscriber runs on the key a sample came on (`parse_key`: a bad key is
dropped as "bad-key" like a bad payload). Apart from the payloads because a key is
checked before, and without, decoding anything.
"""

from __future__ import annotations

from dataclasses import dataclass

from .. import model
from .fields import PREFIX, STATE, InvalidMessage, valid_run_id


class Keys:
    """Key-expression builders for one run (design.md §2)."""

    def __init__(self, run: str):
        if not valid_run_id(run):
            raise ValueError(f"run id must be letters, digits and '-': {run!r}")
        self.run = run
        self.prefix = f"{PREFIX}/{run}"

    def all(self) -> str:
        return f"{self.prefix}/**"

    def truth(self, emitter: str) -> str:  # emitter "target/0" or "mobile/1"
        return f"{self.prefix}/truth/{emitter}"

    def truth_all(self) -> str:
        return f"{self.prefix}/truth/**"

    def toa(self, receiver: str, emitter: str) -> str:
        return f"{self.prefix}/toa/{receiver}/{emitter}"

    def toa_all(self) -> str:
        return f"{self.prefix}/toa/**"

    def estimate(self, target: str = model.TARGET_ID) -> str:
        return f"{self.prefix}/estimate/{target}"

    def estimate_all(self) -> str:
        return f"{self.prefix}/estimate/**"

    def cmd(self, mobile: str) -> str:
        return f"{self.prefix}/cmd/{mobile}"

    def cmd_all(self) -> str:
        return f"{self.prefix}/cmd/**"

    def state(self, target: str = model.TARGET_ID) -> str:
        """Fusion's track state of `target` (only fusion publishes there)."""
        return f"{self.prefix}/state/fusion/{target}"

    def state_all(self) -> str:
        return f"{self.prefix}/state/**"

    def health(self, service: str, ident: str | int) -> str:
        return f"{self.prefix}/health/{service}/{ident}"

    def health_all(self, service: str | None = None) -> str:
        """Every service's health key, or every instance of one service."""
        return f"{self.prefix}/health/" + ("**" if service is None else f"{service}/*")


@dataclass(frozen=True)
class ParsedKey:
    """What a key says: its kind and the entity ids in it."""

    run: str
    kind: str  # truth | toa | estimate | cmd | state | health
    entity: str = ""  # truth: emitter; toa: receiver; estimate, state: target; cmd: mobile
    emitter: str = ""  # toa only
    service: str = ""  # health, state (its publisher: "fusion")
    ident: str = ""  # health only


STOPPING = "stopping"  # "<health key>/stopping": the token of a service leaving on purpose


def announced_stop(key: str) -> str | None:
    """"service/ident" of a "<health key>/stopping" announcement (a planned stop), else
    None (any other key, valid or not)."""
    base, _, last = key.rpartition("/")
    if last != STOPPING:
        return None
    try:
        pk = parse_key(base)
    except InvalidMessage:
        return None
    return f"{pk.service}/{pk.ident}" if pk.kind == "health" else None


def _entity(kind: str, index: str) -> str:
    ent = f"{kind}/{index}"
    model.parse_entity(ent)  # raises ValueError
    return ent


def parse_key(key: str) -> ParsedKey:
    """Parse any key of §2; raise InvalidMessage("bad-key") for anything else."""
    parts = str(key).split("/")
    try:
        if len(parts) < 4 or parts[0] != PREFIX or not valid_run_id(parts[1]):
            raise ValueError
        run, kind, rest = parts[1], parts[2], parts[3:]
        if kind == "truth" and len(rest) == 2 and rest[0] in ("target", "mobile"):
            return ParsedKey(run, kind, entity=_entity(*rest))
        if kind == "toa" and len(rest) == 4 and rest[0] in ("anchor", "mobile"):
            rec, emi = _entity(rest[0], rest[1]), _entity(rest[2], rest[3])
            if rest[2] not in ("target", "mobile") or (rest[0] == "mobile"
                                                        and rest[2] != "target"):
                raise ValueError
            return ParsedKey(run, kind, entity=rec, emitter=emi)
        if kind == "estimate" and len(rest) == 2 and rest[0] == "target":
            return ParsedKey(run, kind, entity=_entity(*rest))
        if kind == "cmd" and len(rest) == 2 and rest[0] == "mobile":
            return ParsedKey(run, kind, entity=_entity(*rest))
        if kind == STATE and len(rest) == 3 and rest[:2] == ["fusion", "target"]:
            return ParsedKey(run, kind, entity=_entity(*rest[1:]), service=rest[0])
        if kind == "health" and len(rest) == 2:
            return ParsedKey(run, kind, service=rest[0], ident=rest[1])
    except ValueError:
        pass
    raise InvalidMessage("bad-key", str(key))


def kind_of_key(key: str) -> str:
    """The message kind of a key, "other" if it is not one of §2's."""
    try:
        return parse_key(key).kind
    except InvalidMessage:
        return "other"
