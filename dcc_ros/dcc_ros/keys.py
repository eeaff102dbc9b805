"""Where a swarm's key comes from: the environment (DCC_SWARM_KEY, hex), or a file (DCC_SWARM_KEY_FILE).

A key file lets several hosts share one key without it standing in the environment of every process (where
any process of the same user can read it from /proc). The file holds the hex key on one line and must be a
regular file readable by its owner alone (mode 0600 or stricter): a key others can read is refused.
Every entry point signs by default: `dcc-swarm` and the launch file make a fresh key when none is given,
and only `--no-auth` (launch argument `no_auth:=true`) runs unsigned.
"""

from __future__ import annotations

import os
import secrets
import stat
from collections.abc import Mapping
from pathlib import Path

SWARM_KEY_ENV = "DCC_SWARM_KEY"
SWARM_KEY_FILE_ENV = "DCC_SWARM_KEY_FILE"
MIN_KEY_BYTES = 16


def parse_key(text: str, source: str) -> bytes:
    try:
        key = bytes.fromhex(text.strip())
    except ValueError:
        raise ValueError(f"{source} must hold a hex string") from None
    if len(key) < MIN_KEY_BYTES:
        raise ValueError(f"{source} must hold at least {MIN_KEY_BYTES} bytes ({2 * MIN_KEY_BYTES} hex digits)")
    return key


def read_key_file(path: str | Path) -> bytes:
    """The key in `path`; refused unless it is a regular file that only its owner may read or write."""
    path = Path(path)
    try:
        info = path.stat()
    except OSError as err:
        raise ValueError(f"swarm key file {path}: {err.strerror}") from None
    if not stat.S_ISREG(info.st_mode):
        raise ValueError(f"swarm key file {path} is not a regular file")
    if info.st_mode & 0o077:
        raise ValueError(f"swarm key file {path} has mode {stat.S_IMODE(info.st_mode):04o}: others could read the "
                         f"key; chmod 600 {path}")
    return parse_key(path.read_text(), f"swarm key file {path}")


def key_from_env(env: Mapping[str, str]) -> bytes | None:
    """The key a process with environment `env` signs with: DCC_SWARM_KEY, else DCC_SWARM_KEY_FILE, else None."""
    text = env.get(SWARM_KEY_ENV, "")
    if text:
        return parse_key(text, SWARM_KEY_ENV)
    path = env.get(SWARM_KEY_FILE_ENV, "")
    return read_key_file(path) if path else None


def write_key_file(path: str | Path, key: bytes | None = None) -> bytes:
    """Write a (fresh, unless given) key to `path` with mode 0600, created so: never readable by others."""
    key = key if key is not None else secrets.token_bytes(MIN_KEY_BYTES)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    try:
        os.fchmod(fd, 0o600)
        os.write(fd, (key.hex() + "\n").encode())
    finally:
        os.close(fd)
    return key


def launch_key_env(env: Mapping[str, str], no_auth: bool = False, key_file: str = "") -> dict[str, str | None]:
    """The environment changes an entry point makes for its nodes (None: unset), as `dcc-swarm` does: unsigned only
    with `no_auth`; a key file given (argument or DCC_SWARM_KEY_FILE) is checked and handed on by its path; a key in
    the environment is kept; otherwise a fresh key. Raises ValueError for a bad key or key file."""
    if no_auth:
        return {SWARM_KEY_ENV: None, SWARM_KEY_FILE_ENV: None}
    path = key_file or env.get(SWARM_KEY_FILE_ENV, "")
    if path and not env.get(SWARM_KEY_ENV):
        read_key_file(path)  # refuse a bad file here, before any node starts
        return {SWARM_KEY_FILE_ENV: str(Path(path).resolve())}
    if env.get(SWARM_KEY_ENV):
        parse_key(env[SWARM_KEY_ENV], SWARM_KEY_ENV)
        return {}
    return {SWARM_KEY_ENV: secrets.token_hex(MIN_KEY_BYTES)}
