"""A participant's files in a --secure directory, as the wire reads them: `Identity` (the
CA certificate, its own certificate and key, the policy; Zenoh's TLS section) and
`SecurityError`. security.py makes these files (and re-exports the names); transport.py
reads them here without importing the certificate machinery (cryptography) or what
security.py builds a run's material from (the services' node table).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

CA_CERT, CA_KEY, POLICY, ROUTER_CONFIG = "ca.pem", "ca.key", "policy.json5", "router.json5"


class SecurityError(ValueError):
    """Missing or unusable key material (one line, for the command line)."""


@dataclass(frozen=True)
class Identity:
    """One participant's files in a secure directory."""

    directory: Path
    common_name: str

    @property
    def ca(self) -> Path:
        return self.directory / CA_CERT

    @property
    def cert(self) -> Path:
        return self.directory / f"{self.common_name}.pem"

    @property
    def key(self) -> Path:
        return self.directory / f"{self.common_name}.key"

    @property
    def policy(self) -> Path:
        return self.directory / POLICY

    def check(self, need_policy: bool = False) -> Identity:
        """Raise SecurityError naming the first missing file."""
        want = [self.ca, self.cert, self.key] + ([self.policy] if need_policy else [])
        for path in want:
            if not path.is_file():
                raise SecurityError(f"no {path.name} in {self.directory} (for "
                                    f"{self.common_name}: generate it with python -m "
                                    "toatrack.security)")
        return self

    def tls(self, root: str | Path | None = None) -> dict:
        """Zenoh's `transport/link/tls` section: mutual TLS with this identity, on both
        the links it accepts and the ones it opens. `root` rewrites the directory (the
        path the files have where the config is used, e.g. inside a container)."""
        base = Path(root) if root is not None else self.directory
        cert, key = str(base / self.cert.name), str(base / self.key.name)
        return {"root_ca_certificate": str(base / CA_CERT), "enable_mtls": True,
                "listen_certificate": cert, "listen_private_key": key,
                "connect_certificate": cert, "connect_private_key": key,
                "verify_name_on_connect": True, "close_link_on_expiration": True}

    def load_policy(self) -> dict:
        return json.loads(self.policy.read_text())
