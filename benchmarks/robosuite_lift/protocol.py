"""The wire between the policy (.venv) and robosuite (.venv-robosuite): one JSON object per
line each way, arrays as {"dtype", "shape", "b64"} (their raw bytes, base64). Plain JSON and
numpy only, so both environments import this file (numpy 2 on one side, 1.26 on the other)
and nothing is unpickled: a reply can only ever be data.
"""

from __future__ import annotations

import base64
import json
from typing import IO, Any

import numpy as np

DTYPES = ("uint8", "int32", "int64", "float32", "float64", "bool")  # what may cross


def encode(value: Any) -> Any:
    """JSON-ready: arrays become {"dtype", "shape", "b64"}, dicts and lists recursively."""
    if isinstance(value, np.ndarray):
        arr = np.ascontiguousarray(value)
        if arr.dtype.name not in DTYPES:
            raise TypeError(f"protocol: {arr.dtype} arrays do not cross the wire")
        data = base64.b64encode(arr.tobytes()).decode("ascii")
        return {"__array__": True, "dtype": arr.dtype.name, "shape": list(arr.shape), "b64": data}
    if isinstance(value, dict):
        return {str(k): encode(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [encode(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    return value


def decode(value: Any) -> Any:
    """The inverse of `encode`; an array's bytes must fill its shape exactly."""
    if isinstance(value, dict):
        if value.get("__array__") is True:
            dtype = str(value["dtype"])
            if dtype not in DTYPES:
                raise ValueError(f"protocol: refused array dtype {dtype!r}")
            shape = tuple(int(s) for s in value["shape"])
            raw = base64.b64decode(value["b64"], validate=True)
            return np.frombuffer(raw, dtype=dtype).reshape(shape).copy()
        return {k: decode(v) for k, v in value.items()}
    if isinstance(value, list):
        return [decode(v) for v in value]
    return value


def send(stream: IO[str], message: dict[str, Any]) -> None:
    stream.write(json.dumps(encode(message)) + "\n")
    stream.flush()


def receive(stream: IO[str]) -> dict[str, Any] | None:
    """The next message, or None at the end of the stream."""
    line = stream.readline()
    if not line:
        return None
    message = decode(json.loads(line))
    if not isinstance(message, dict):
        raise ValueError("protocol: a message must be a JSON object")
    return message
