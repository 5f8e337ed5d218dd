"""A user's TOML file read with one-line errors (the sweep and tune files)."""

from __future__ import annotations

import os
import tomllib


def read_toml(path: os.PathLike | str, what: str, error: type[Exception]) -> dict:
    """The table of the TOML file ``path``; ``error("<what> file PATH: …")`` when it is missing,
    a directory, unreadable or not valid TOML (UTF-8)."""
    where = os.fspath(path)
    try:
        with open(path, "rb") as f:
            raw = f.read()
    except FileNotFoundError:
        raise error(f"{what} file {where}: no such file") from None
    except IsADirectoryError:
        raise error(f"{what} file {where}: is a directory, expected a TOML file") from None
    except OSError as e:
        raise error(f"{what} file {where}: cannot read it ({e.strerror})") from None
    try:
        return tomllib.loads(raw.decode("utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
        raise error(f"{what} file {where}: not valid TOML ({e})") from None
