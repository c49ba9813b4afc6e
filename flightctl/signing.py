"""MAVLink 2 signing keys: reading a key file safely.  The signing itself is pymavlink's
(:meth:`flightctl.link.MavLink.enable_signing`); nothing here signs or checks a packet."""
from __future__ import annotations

import os
import stat

from flightctl.link import LinkError

KEY_BYTES = 32


def load_signing_key(path: str | os.PathLike) -> bytes:
    """A MAVLink 2 signing key from a file: 32 raw bytes, or 64 hex digits (a trailing newline
    allowed).  Refused (LinkError, with the reason) when the file is not a regular file, when group
    or others have any permission on it (as ssh refuses a private key), or when it has another size."""
    path = os.fspath(path)
    try:
        st = os.stat(path)
    except OSError as exc:
        raise LinkError(f"signing key {path}: {exc.strerror or exc}") from exc
    if not stat.S_ISREG(st.st_mode):
        raise LinkError(f"signing key {path}: not a regular file")
    if st.st_mode & 0o077:
        raise LinkError(f"signing key {path}: group or others may access it (mode {stat.S_IMODE(st.st_mode):04o});"
                        f" run chmod 600 {path}")
    with open(path, "rb") as f:
        data = f.read(4 * KEY_BYTES + 1)
    if len(data) == KEY_BYTES:
        return data
    text = data.strip()
    if len(text) == 2 * KEY_BYTES:
        try:
            return bytes.fromhex(text.decode("ascii"))
        except (UnicodeDecodeError, ValueError):
            pass
    raise LinkError(f"signing key {path}: want {KEY_BYTES} raw bytes or {2 * KEY_BYTES} hex digits, "
                    f"got {len(data)} bytes")
