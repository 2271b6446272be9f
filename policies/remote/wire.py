"""openpi's wire format, written here: msgpack frames whose numpy arrays are plain maps.

An array is ``{b"__ndarray__": True, b"data": <raw bytes>, b"dtype": <numpy typestr>, b"shape": [..]}`` and a numpy
scalar ``{b"__npgeneric__": True, b"data": <value>, b"dtype": <typestr>}`` (openpi-client's ``msgpack_numpy``); the
maps' keys may also arrive as text. Only little-endian numbers (and fixed-width strings) cross: big-endian arrays are
swapped before packing, bfloat16 is packed as float32 (numpy reads no bf16), and a frame naming any other dtype
(objects above all: nothing is ever unpickled), a shape that does not match its data, or anything that is not
msgpack is refused with ``WireError``. Decoded arrays are read-only views of the frame: copy one before torch.
"""

from __future__ import annotations

import math
from typing import Any

import msgpack
import numpy as np

KINDS = "biufUS"  # bool, integers, floats, fixed-width text and bytes
MAX_DIMS = 32


class WireError(ValueError):
    """A frame that is not this format (not msgpack, a refused dtype, a shape that does not fit its data)."""


def _encode(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        if value.dtype.name == "bfloat16":
            value = value.astype(np.float32)
        if value.dtype.kind not in KINDS:
            raise TypeError(f"cannot send an array of dtype {value.dtype}")
        array = value.astype(value.dtype.newbyteorder("<"), order="C", copy=False)  # 0-d stays 0-d
        return {b"__ndarray__": True, b"data": array.tobytes(), b"dtype": array.dtype.str,
                b"shape": list(array.shape)}
    if isinstance(value, np.generic):
        if value.dtype.kind not in KINDS:
            raise TypeError(f"cannot send a scalar of dtype {value.dtype}")
        return {b"__npgeneric__": True, b"data": value.item(), b"dtype": value.dtype.newbyteorder("<").str}
    raise TypeError(f"cannot send a {type(value).__name__}")


def _field(message: dict, key: str) -> Any:
    return message[key.encode()] if key.encode() in message else message.get(key)


def _dtype(text: Any) -> np.dtype:
    try:
        dtype = np.dtype(text.decode() if isinstance(text, bytes) else str(text))
    except (TypeError, ValueError, UnicodeDecodeError):
        raise WireError(f"unknown dtype {text!r}") from None
    if dtype.kind not in KINDS or dtype.hasobject or dtype.byteorder == ">" or dtype.itemsize == 0:
        raise WireError(f"dtype {text!r} is refused: only little-endian bool, integer, float and fixed-width text "
                        f"arrays cross the wire")
    return dtype


def _decode(message: dict) -> Any:
    if b"__ndarray__" in message or "__ndarray__" in message:
        dtype, data, shape = _dtype(_field(message, "dtype")), _field(message, "data"), _field(message, "shape")
        if not isinstance(data, bytes):
            raise WireError("an array's data must be bytes")
        if not isinstance(shape, list | tuple) or len(shape) > MAX_DIMS or \
                not all(isinstance(n, int) and not isinstance(n, bool) and n >= 0 for n in shape):
            raise WireError(f"an array's shape must be a list of at most {MAX_DIMS} sizes >= 0, got {shape!r}")
        if math.prod(shape) * dtype.itemsize != len(data):
            raise WireError(f"an array of shape {list(shape)} and dtype {dtype.str} needs "
                            f"{math.prod(shape) * dtype.itemsize} bytes, the frame holds {len(data)}")
        return np.frombuffer(data, dtype=dtype).reshape(shape)
    if b"__npgeneric__" in message or "__npgeneric__" in message:
        dtype = _dtype(_field(message, "dtype"))
        try:
            return dtype.type(_field(message, "data"))
        except (TypeError, ValueError, OverflowError):
            raise WireError(f"a scalar of dtype {dtype.str} cannot hold {_field(message, 'data')!r}") from None
    return message


def packb(value: Any) -> bytes:
    """One frame of ``value`` (maps, lists, text, numbers, numpy arrays and scalars)."""
    return msgpack.packb(value, default=_encode, use_bin_type=True)


def unpackb(frame: bytes) -> Any:
    """The value of one frame; ``WireError`` when it is not a frame of this format."""
    try:
        return msgpack.unpackb(frame, object_hook=_decode, raw=False)
    except WireError:
        raise
    except Exception as error:  # msgpack's own errors: ExtraData, FormatError, StackError, ValueError, TypeError
        raise WireError(f"not a msgpack frame ({type(error).__name__}{': ' + str(error) if str(error) else ''})") from None
