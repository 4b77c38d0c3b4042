"""numpy arrays to and from `dice.v1.Tensor`, and tensor specs to Gymnasium spaces.

The wire layout is raw little-endian, C-contiguous bytes (the KServe v2 raw tensor), so a
decode is `np.frombuffer(...).reshape(shape)`: zero copy, and the array is read-only.

Example:
    >>> import numpy as np
    >>> from dice_rl.tensor import to_tensor, to_numpy
    >>> t = to_tensor(np.arange(6.0).reshape(2, 3))  # float64 in, float32 on the wire
    >>> (t.dtype, list(t.shape), len(t.data))
    (1, [2, 3], 24)
    >>> to_numpy(t)
    array([[0., 1., 2.],
           [3., 4., 5.]], dtype=float32)
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import numpy.typing as npt
from gymnasium import spaces

from dice_rl._proto.dice.v1 import tensor_pb2

__all__ = [
    "box_from_spec",
    "numpy_dtype",
    "spec_from_box",
    "to_numpy",
    "to_tensor",
    "wire_dtype",
]

_NUMPY_OF: dict[int, np.dtype[Any]] = {
    tensor_pb2.DTYPE_FLOAT32: np.dtype("<f4"),
    tensor_pb2.DTYPE_FLOAT64: np.dtype("<f8"),
    tensor_pb2.DTYPE_INT64: np.dtype("<i8"),
    tensor_pb2.DTYPE_INT32: np.dtype("<i4"),
    tensor_pb2.DTYPE_UINT8: np.dtype("u1"),
    tensor_pb2.DTYPE_BOOL: np.dtype("bool"),
}
_WIRE_OF: dict[np.dtype[Any], int] = {v: k for k, v in _NUMPY_OF.items()}


def numpy_dtype(dtype: int) -> np.dtype[Any]:
    """The numpy dtype of a wire `DType` value; `ValueError` for DTYPE_UNSPECIFIED."""
    try:
        return _NUMPY_OF[dtype]
    except KeyError:
        raise ValueError(f"no numpy dtype for wire dtype {dtype}") from None


def wire_dtype(dtype: npt.DTypeLike) -> int:
    """The wire `DType` value of a numpy dtype; `ValueError` for unsupported ones."""
    dt = np.dtype(dtype).newbyteorder("<") if np.dtype(dtype).itemsize > 1 else np.dtype(dtype)
    try:
        return _WIRE_OF[dt]
    except KeyError:
        raise ValueError(f"numpy dtype {np.dtype(dtype)} has no wire dtype") from None


def to_tensor(array: npt.ArrayLike, dtype: npt.DTypeLike = np.float32) -> tensor_pb2.Tensor:
    """Encodes an array as a `Tensor` of `dtype` (converted, little-endian, C-contiguous).

    Args:
        array: Any array-like; float64 input is converted to the (default) float32, the
            dtype the server expects for observations, actions, rewards and noise.
        dtype: Element type on the wire (float32, float64, int64, int32, uint8 or bool).
    """
    dt = np.dtype(dtype)
    if dt.itemsize > 1:
        dt = dt.newbyteorder("<")
    # Not np.ascontiguousarray: it turns a scalar into shape [1].
    arr = np.asarray(array, dtype=dt, order="C")
    return tensor_pb2.Tensor(
        dtype=wire_dtype(dt),  # type: ignore[arg-type]
        shape=arr.shape,
        data=arr.tobytes(),
    )


def to_numpy(tensor: tensor_pb2.Tensor) -> npt.NDArray[Any]:
    """Decodes a `Tensor` without copying; the result is read-only.

    Raises:
        ValueError: The dtype is unspecified or `data` does not hold `prod(shape)` elements.
    """
    dt = numpy_dtype(tensor.dtype)
    shape = tuple(int(d) for d in tensor.shape)
    expected = int(np.prod(shape, dtype=np.int64)) * dt.itemsize
    if len(tensor.data) != expected:
        raise ValueError(
            f"tensor data: expected {expected} bytes for shape {list(shape)} of {dt}, "
            f"got {len(tensor.data)}"
        )
    return np.frombuffer(tensor.data, dtype=dt).reshape(shape)


def box_from_spec(spec: tensor_pb2.TensorSpec) -> spaces.Box:
    """The Gymnasium `Box` of one element of `spec` (leading -1 batch dimensions dropped).

    Missing bounds become -inf / +inf.

    Example:
        >>> from dice_rl.pb import tensor_pb2
        >>> spec = tensor_pb2.TensorSpec(
        ...     name="action", dtype=1, shape=[2], low=[-1, -1], high=[1, 1])
        >>> box_from_spec(spec)
        Box(-1.0, 1.0, (2,), float32)
    """
    dims = list(spec.shape)
    while dims and dims[0] == -1:
        dims.pop(0)
    if any(d < 0 for d in dims):
        raise ValueError(f"spec {spec.name!r}: free dimension inside shape {list(spec.shape)}")
    shape = tuple(int(d) for d in dims)
    dt = numpy_dtype(spec.dtype) if spec.dtype else np.dtype(np.float32)
    low = _bound(spec.low, shape, -np.inf, dt, spec.name, "low")
    high = _bound(spec.high, shape, np.inf, dt, spec.name, "high")
    return spaces.Box(low=low, high=high, shape=shape, dtype=dt)  # type: ignore[arg-type]


def _bound(
    values: Sequence[float],
    shape: tuple[int, ...],
    fill: float,
    dtype: np.dtype[Any],
    name: str,
    which: str,
) -> npt.NDArray[Any]:
    size = int(np.prod(shape, dtype=np.int64))
    if len(values) == 0:
        return np.full(shape, fill, dtype=dtype)
    if len(values) != size:
        raise ValueError(f"spec {name!r}: {which} has {len(values)} values, shape needs {size}")
    return np.asarray(values, dtype=dtype).reshape(shape)


def spec_from_box(name: str, box: spaces.Box) -> tensor_pb2.TensorSpec:
    """A float32 `TensorSpec` for one element of a `Box` (flattened bounds).

    A bound is sent only when all its elements are finite ("empty when unbounded").
    """
    low = np.asarray(box.low, dtype=np.float64).ravel()
    high = np.asarray(box.high, dtype=np.float64).ravel()
    return tensor_pb2.TensorSpec(
        name=name,
        dtype=tensor_pb2.DTYPE_FLOAT32,
        shape=list(box.shape),
        low=low.tolist() if np.all(np.isfinite(low)) else [],
        high=high.tolist() if np.all(np.isfinite(high)) else [],
    )
