//! Building and reading [`pb::Tensor`]s: raw little-endian, C-contiguous bytes with a dtype
//! and a shape (the KServe v2 / Triton raw tensor layout of `tensor.proto`).
//!
//! ```
//! use dice_proto::tensor::{f32_tensor, to_f32};
//!
//! let t = f32_tensor(&[1.0, 2.0, 3.0, 4.0, 5.0, 6.0], &[2, 3]);
//! assert_eq!(t.data.len(), 24);
//! assert_eq!(to_f32(&t).unwrap(), vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0]);
//! ```

use crate::pb::{self, DType};

/// Why a tensor could not be read.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum TensorError {
    /// The tensor's dtype is not the one asked for.
    #[error("dtype: expected {expected}, got {actual}")]
    WrongDtype {
        /// The dtype the reader wanted.
        expected: &'static str,
        /// The dtype on the wire (its proto name, or the raw number when unknown).
        actual: String,
    },
    /// A dimension is negative.
    #[error("shape {shape:?}: dimensions must be >= 0")]
    NegativeDim {
        /// The offending shape.
        shape: Vec<i64>,
    },
    /// The element count or byte size does not fit in memory.
    #[error("shape {shape:?}: element count overflows")]
    Overflow {
        /// The offending shape.
        shape: Vec<i64>,
    },
    /// `data` does not hold `prod(shape) * itemsize` bytes.
    #[error("data: expected {expected} bytes ({dtype} of shape {shape:?}), got {actual}")]
    WrongLength {
        /// Element type name.
        dtype: &'static str,
        /// Declared shape.
        shape: Vec<i64>,
        /// `prod(shape) * itemsize`.
        expected: usize,
        /// Bytes present.
        actual: usize,
    },
    /// A bool tensor holds a byte other than 0 or 1.
    #[error("data: bool element {index} is {value}, expected 0 or 1")]
    InvalidBool {
        /// Flat index of the element.
        index: usize,
        /// Its byte value.
        value: u8,
    },
}

/// Proto name of a dtype number as it appears on the wire (`DTYPE_FLOAT32`, or the number).
pub fn dtype_name(dtype: i32) -> String {
    DType::try_from(dtype)
        .map(|d| d.as_str_name().to_string())
        .unwrap_or_else(|_| format!("unknown dtype {dtype}"))
}

/// Bytes per element of `dtype` (0 for `DTYPE_UNSPECIFIED`).
pub fn itemsize(dtype: DType) -> usize {
    match dtype {
        DType::DtypeUnspecified => 0,
        DType::DtypeFloat64 | DType::DtypeInt64 => 8,
        DType::DtypeFloat32 | DType::DtypeInt32 => 4,
        DType::DtypeUint8 | DType::DtypeBool => 1,
    }
}

/// Number of elements of `shape` (1 for a scalar), refusing negative or overflowing shapes.
pub fn numel(shape: &[i64]) -> Result<usize, TensorError> {
    shape.iter().try_fold(1usize, |acc, &d| {
        let d = usize::try_from(d).map_err(|_| TensorError::NegativeDim {
            shape: shape.to_vec(),
        })?;
        acc.checked_mul(d).ok_or_else(|| TensorError::Overflow {
            shape: shape.to_vec(),
        })
    })
}

/// Panics unless `len` elements fill `shape`: building a tensor from inconsistent local
/// data is a bug of the caller.
fn check_build(len: usize, shape: &[i64]) {
    let n = numel(shape).unwrap_or_else(|e| panic!("tensor shape {shape:?}: {e}"));
    assert_eq!(
        n, len,
        "tensor of shape {shape:?} needs {n} elements, got {len}"
    );
}

/// Float32 tensor of `shape` from `data` in C order.
///
/// # Panics
/// If `data.len()` is not the element count of `shape` (a bug of the caller).
pub fn f32_tensor(data: &[f32], shape: &[i64]) -> pb::Tensor {
    check_build(data.len(), shape);
    pb::Tensor {
        dtype: DType::DtypeFloat32 as i32,
        shape: shape.to_vec(),
        data: data.iter().flat_map(|v| v.to_le_bytes()).collect(),
    }
}

/// Int64 tensor of `shape` from `data` in C order.
///
/// # Panics
/// If `data.len()` is not the element count of `shape` (a bug of the caller).
pub fn i64_tensor(data: &[i64], shape: &[i64]) -> pb::Tensor {
    check_build(data.len(), shape);
    pb::Tensor {
        dtype: DType::DtypeInt64 as i32,
        shape: shape.to_vec(),
        data: data.iter().flat_map(|v| v.to_le_bytes()).collect(),
    }
}

/// Uint8 tensor (images) of `shape` from `data` in C order.
///
/// # Panics
/// If `data.len()` is not the element count of `shape` (a bug of the caller).
pub fn u8_tensor(data: &[u8], shape: &[i64]) -> pb::Tensor {
    check_build(data.len(), shape);
    pb::Tensor {
        dtype: DType::DtypeUint8 as i32,
        shape: shape.to_vec(),
        data: data.to_vec(),
    }
}

/// Bool tensor (one byte per element, 0 or 1) of `shape` from `data` in C order.
///
/// # Panics
/// If `data.len()` is not the element count of `shape` (a bug of the caller).
pub fn bool_tensor(data: &[bool], shape: &[i64]) -> pb::Tensor {
    check_build(data.len(), shape);
    pb::Tensor {
        dtype: DType::DtypeBool as i32,
        shape: shape.to_vec(),
        data: data.iter().map(|&b| u8::from(b)).collect(),
    }
}

/// Checks dtype and byte length; returns the element count.
fn check_read(t: &pb::Tensor, want: DType) -> Result<usize, TensorError> {
    if t.dtype != want as i32 {
        return Err(TensorError::WrongDtype {
            expected: want.as_str_name(),
            actual: dtype_name(t.dtype),
        });
    }
    let n = numel(&t.shape)?;
    let expected = n
        .checked_mul(itemsize(want))
        .ok_or_else(|| TensorError::Overflow {
            shape: t.shape.clone(),
        })?;
    if t.data.len() != expected {
        return Err(TensorError::WrongLength {
            dtype: want.as_str_name(),
            shape: t.shape.clone(),
            expected,
            actual: t.data.len(),
        });
    }
    Ok(n)
}

/// Elements of a float32 tensor in C order.
pub fn to_f32(t: &pb::Tensor) -> Result<Vec<f32>, TensorError> {
    check_read(t, DType::DtypeFloat32)?;
    Ok(t.data
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect())
}

/// Elements of an int64 tensor in C order.
pub fn to_i64(t: &pb::Tensor) -> Result<Vec<i64>, TensorError> {
    check_read(t, DType::DtypeInt64)?;
    Ok(t.data
        .chunks_exact(8)
        .map(|b| i64::from_le_bytes([b[0], b[1], b[2], b[3], b[4], b[5], b[6], b[7]]))
        .collect())
}

/// Elements of a bool tensor in C order; a byte other than 0 or 1 is an error.
pub fn to_bool(t: &pb::Tensor) -> Result<Vec<bool>, TensorError> {
    check_read(t, DType::DtypeBool)?;
    t.data
        .iter()
        .enumerate()
        .map(|(index, &value)| match value {
            0 => Ok(false),
            1 => Ok(true),
            _ => Err(TensorError::InvalidBool { index, value }),
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn f32_round_trip_is_little_endian_c_order() {
        let t = f32_tensor(&[1.0, -2.5, 3.25, 0.0, 5.0, 6.0], &[2, 3]);
        assert_eq!(t.shape, vec![2, 3]);
        assert_eq!(&t.data[..4], &1.0f32.to_le_bytes());
        assert_eq!(to_f32(&t).unwrap(), vec![1.0, -2.5, 3.25, 0.0, 5.0, 6.0]);
    }

    #[test]
    fn i64_and_bool_round_trip() {
        let t = i64_tensor(&[-1, 0, i64::MAX], &[3]);
        assert_eq!(to_i64(&t).unwrap(), vec![-1, 0, i64::MAX]);
        let b = bool_tensor(&[true, false, true, true], &[2, 2]);
        assert_eq!(b.data, vec![1, 0, 1, 1]);
        assert_eq!(to_bool(&b).unwrap(), vec![true, false, true, true]);
    }

    #[test]
    fn scalar_and_empty_shapes() {
        assert_eq!(numel(&[]).unwrap(), 1);
        assert_eq!(numel(&[0, 5]).unwrap(), 0);
        let t = f32_tensor(&[], &[0, 3]);
        assert!(to_f32(&t).unwrap().is_empty());
        assert_eq!(to_f32(&f32_tensor(&[7.0], &[])).unwrap(), vec![7.0]);
    }

    #[test]
    fn bad_length_names_expected_and_actual_bytes() {
        let mut t = f32_tensor(&[1.0, 2.0], &[2]);
        t.data.pop();
        let err = to_f32(&t).unwrap_err();
        assert_eq!(
            err,
            TensorError::WrongLength {
                dtype: "DTYPE_FLOAT32",
                shape: vec![2],
                expected: 8,
                actual: 7
            }
        );
        assert!(err.to_string().contains("expected 8 bytes"), "{err}");
        assert!(err.to_string().contains("got 7"), "{err}");
    }

    #[test]
    fn wrong_dtype_is_refused() {
        let t = i64_tensor(&[1, 2], &[2]);
        let err = to_f32(&t).unwrap_err();
        assert_eq!(
            err.to_string(),
            "dtype: expected DTYPE_FLOAT32, got DTYPE_INT64"
        );
        let unknown = pb::Tensor {
            dtype: 42,
            shape: vec![],
            data: vec![],
        };
        assert!(to_bool(&unknown).unwrap_err().to_string().contains("42"));
    }

    #[test]
    fn negative_and_overflowing_shapes_are_refused() {
        assert!(matches!(
            numel(&[2, -1]),
            Err(TensorError::NegativeDim { .. })
        ));
        assert!(matches!(
            numel(&[i64::MAX, i64::MAX]),
            Err(TensorError::Overflow { .. })
        ));
    }

    #[test]
    fn bool_bytes_other_than_zero_or_one_are_refused() {
        let mut t = bool_tensor(&[true, false], &[2]);
        t.data[1] = 2;
        assert_eq!(
            to_bool(&t).unwrap_err(),
            TensorError::InvalidBool { index: 1, value: 2 }
        );
    }

    #[test]
    #[should_panic(expected = "needs 4 elements, got 3")]
    fn building_with_inconsistent_shape_panics() {
        f32_tensor(&[1.0, 2.0, 3.0], &[2, 2]);
    }
}
