"""Reading one array from an .npz file with its size known before anything is allocated.

`np.load` inflates a member whole before its shape can be checked (a 0.3 MB file can hold 300 MB of zeros) and
trusts the header's shape; this reader parses the .npy header from the zip member first, refuses a shape or dtype
that is not wanted or too large, then reads exactly the bytes the header promises.
"""

from __future__ import annotations

import math
import zipfile
from pathlib import Path

import numpy as np
from numpy.typing import NDArray


class NpzError(ValueError):
    """An .npz file, or the array asked for, that cannot be read within the limits."""


def read_npz_array(
    path: str | Path,
    name: str,
    dtypes: tuple[str, ...],
    ndim: int,
    max_bytes: int,
    trailing_shape: tuple[int, ...] = (),
) -> NDArray:
    """The array `name` of the .npz at `path`: one of `dtypes`, `ndim` dimensions ending in `trailing_shape`,
    at most `max_bytes`."""
    p = Path(path)
    try:
        with zipfile.ZipFile(p) as archive:
            members = {n.removesuffix(".npy"): n for n in archive.namelist()}
            if name not in members:
                raise NpzError(f"no '{name}' array (found: {', '.join(sorted(members)) or 'none'})")
            with archive.open(members[name]) as member:
                version = np.lib.format.read_magic(member)
                readers = {(1, 0): np.lib.format.read_array_header_1_0, (2, 0): np.lib.format.read_array_header_2_0}
                if version not in readers:
                    raise NpzError(f"{name}: unsupported .npy format version {version}")
                shape, fortran_order, dtype = readers[version](member, max_header_size=10_000)
                if dtype.hasobject or dtype.str.lstrip("<>|=") not in {d.lstrip("<>|=") for d in dtypes}:
                    raise NpzError(f"{name}: dtype {dtype.str}, expected {' or '.join(dtypes)}")
                if len(shape) != ndim:
                    raise NpzError(f"{name}: shape {shape} is not {ndim}-dimensional")
                if trailing_shape and tuple(shape[ndim - len(trailing_shape) :]) != tuple(trailing_shape):
                    raise NpzError(f"{name}: shape {shape}, expected (..., {', '.join(map(str, trailing_shape))})")
                n_bytes = math.prod(shape) * dtype.itemsize
                if n_bytes > max_bytes:
                    raise NpzError(f"{name}: shape {shape} is {n_bytes} bytes, more than the {max_bytes} allowed")
                # an empty array may still claim absurd other sides, which numpy refuses to make: bound them too
                if math.prod(max(d, 1) for d in shape) * dtype.itemsize > max_bytes:
                    raise NpzError(f"{name}: empty shape {shape} with sides larger than {max_bytes} bytes allow")
                data = member.read(n_bytes)
                if len(data) != n_bytes:
                    raise NpzError(f"{name}: truncated ({len(data)} of {n_bytes} bytes)")
    except (zipfile.BadZipFile, EOFError) as exc:
        raise NpzError(f"not an .npz (zip) file ({exc or type(exc).__name__})") from None
    except OSError as exc:
        raise NpzError(f"cannot read: {exc.strerror or exc}") from None
    except ValueError as exc:  # numpy's header parser: a malformed header
        if isinstance(exc, NpzError):
            raise
        raise NpzError(f"{name}: malformed .npy header ({exc})") from None
    arr = np.frombuffer(data, dtype=dtype).reshape(shape, order="F" if fortran_order else "C")
    return np.ascontiguousarray(arr)
