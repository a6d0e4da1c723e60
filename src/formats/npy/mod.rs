//! NumPy `.npy` files holding pickled Python objects, as RH20T stores its metadata: the one
//! codec both the episode writer and the RH20T reader use.
//!
//! Writing produces what `numpy.load(path, allow_pickle=True).item()` accepts: an npy v1.0 header
//! for a 0-d object array, then a protocol-3 pickle of that array whose element is the value, with
//! real ndarrays where [`Value::Array`] is used. Reading accepts pickles of protocols 2 to 5 from
//! NumPy 1.x and 2.x, and plain numeric npy files. The reader never executes anything: the only
//! globals it knows are NumPy's array, buffer and scalar reconstructors and `_codecs.encode`;
//! anything else is an error. (Protocol 5's out-of-band buffers are refused; NumPy only uses them when
//! asked to.)

mod pickle;

pub use pickle::{from_pickle, to_pickle};

/// A Python value as far as RH20T's files need.
#[derive(Clone, Debug, PartialEq)]
pub enum Value {
    None,
    Bool(bool),
    Int(i64),
    Float(f64),
    Str(String),
    Bytes(Vec<u8>),
    List(Vec<Value>),
    Tuple(Vec<Value>),
    /// Insertion-ordered (Python dicts are).
    Dict(Vec<(Value, Value)>),
    Array(Array),
}

/// An ndarray: element type, shape, row-major data.
#[derive(Clone, Debug, PartialEq)]
pub struct Array {
    pub shape: Vec<usize>,
    pub data: ArrayData,
}

/// Element storage of an ndarray.
#[derive(Clone, Debug, PartialEq)]
pub enum ArrayData {
    F64(Vec<f64>),
    F32(Vec<f32>),
    I64(Vec<i64>),
    I32(Vec<i32>),
    U16(Vec<u16>),
    U8(Vec<u8>),
    Bool(Vec<bool>),
    Object(Vec<Value>),
}

impl ArrayData {
    pub fn len(&self) -> usize {
        match self {
            ArrayData::F64(v) => v.len(),
            ArrayData::F32(v) => v.len(),
            ArrayData::I64(v) => v.len(),
            ArrayData::I32(v) => v.len(),
            ArrayData::U16(v) => v.len(),
            ArrayData::U8(v) => v.len(),
            ArrayData::Bool(v) => v.len(),
            ArrayData::Object(v) => v.len(),
        }
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// NumPy's type string ("<f8", "|O", ...).
    pub fn descr(&self) -> &'static str {
        match self {
            ArrayData::F64(_) => "<f8",
            ArrayData::F32(_) => "<f4",
            ArrayData::I64(_) => "<i8",
            ArrayData::I32(_) => "<i4",
            ArrayData::U16(_) => "<u2",
            ArrayData::U8(_) => "|u1",
            ArrayData::Bool(_) => "|b1",
            ArrayData::Object(_) => "|O",
        }
    }

    /// Every element as f64 (`None` for object arrays).
    pub fn to_f64(&self) -> Option<Vec<f64>> {
        Some(match self {
            ArrayData::F64(v) => v.clone(),
            ArrayData::F32(v) => v.iter().map(|&x| f64::from(x)).collect(),
            ArrayData::I64(v) => v.iter().map(|&x| x as f64).collect(),
            ArrayData::I32(v) => v.iter().map(|&x| f64::from(x)).collect(),
            ArrayData::U16(v) => v.iter().map(|&x| f64::from(x)).collect(),
            ArrayData::U8(v) => v.iter().map(|&x| f64::from(x)).collect(),
            ArrayData::Bool(v) => v.iter().map(|&x| f64::from(u8::from(x))).collect(),
            ArrayData::Object(_) => return None,
        })
    }
}

impl Array {
    pub fn f64(shape: Vec<usize>, data: Vec<f64>) -> Array {
        debug_assert_eq!(shape.iter().product::<usize>(), data.len());
        Array {
            shape,
            data: ArrayData::F64(data),
        }
    }
}

impl Value {
    pub fn str(s: impl Into<String>) -> Value {
        Value::Str(s.into())
    }

    /// A dict with string keys, in the given order.
    pub fn dict<K: Into<String>>(entries: impl IntoIterator<Item = (K, Value)>) -> Value {
        Value::Dict(
            entries
                .into_iter()
                .map(|(k, v)| (Value::Str(k.into()), v))
                .collect(),
        )
    }

    /// Looks up a string key of a dict.
    pub fn get(&self, key: &str) -> Option<&Value> {
        match self {
            Value::Dict(entries) => entries
                .iter()
                .find(|(k, _)| matches!(k, Value::Str(s) if s == key))
                .map(|(_, v)| v),
            _ => None,
        }
    }

    pub fn as_f64(&self) -> Option<f64> {
        match *self {
            Value::Float(v) => Some(v),
            Value::Int(v) => Some(v as f64),
            _ => None,
        }
    }

    pub fn as_i64(&self) -> Option<i64> {
        match *self {
            Value::Int(v) => Some(v),
            _ => None,
        }
    }

    pub fn as_str(&self) -> Option<&str> {
        match self {
            Value::Str(s) => Some(s),
            _ => None,
        }
    }

    pub fn as_list(&self) -> Option<&[Value]> {
        match self {
            Value::List(v) | Value::Tuple(v) => Some(v),
            _ => None,
        }
    }

    pub fn as_array(&self) -> Option<&Array> {
        match self {
            Value::Array(a) => Some(a),
            _ => None,
        }
    }

    /// Short name of the variant, for error messages.
    pub fn kind(&self) -> &'static str {
        match self {
            Value::None => "None",
            Value::Bool(_) => "bool",
            Value::Int(_) => "int",
            Value::Float(_) => "float",
            Value::Str(_) => "str",
            Value::Bytes(_) => "bytes",
            Value::List(_) => "list",
            Value::Tuple(_) => "tuple",
            Value::Dict(_) => "dict",
            Value::Array(_) => "ndarray",
        }
    }
}

/// Why an npy file or pickle could not be read.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum NpyError {
    #[error("not an npy file: {0}")]
    Format(String),
    #[error("pickle byte {offset}: {message}")]
    Pickle { offset: usize, message: String },
}

const MAGIC: &[u8] = b"\x93NUMPY";

fn header(descr: &str, shape: &[usize]) -> Vec<u8> {
    let shape_text = match shape {
        [] => "()".to_string(),
        [n] => format!("({n},)"),
        dims => format!(
            "({})",
            dims.iter()
                .map(ToString::to_string)
                .collect::<Vec<_>>()
                .join(", ")
        ),
    };
    let mut text =
        format!("{{'descr': '{descr}', 'fortran_order': False, 'shape': {shape_text}, }}");
    // NumPy pads the header with spaces so the data starts on a 64-byte boundary.
    let total = MAGIC.len() + 4 + text.len() + 1;
    text.push_str(&" ".repeat(total.next_multiple_of(64) - total));
    text.push('\n');
    let mut out = Vec::with_capacity(MAGIC.len() + 4 + text.len());
    out.extend_from_slice(MAGIC);
    out.extend_from_slice(&[1, 0]);
    out.extend_from_slice(&(text.len() as u16).to_le_bytes());
    out.extend_from_slice(text.as_bytes());
    out
}

/// A plain little-endian float64 npy file (no pickle): what `numpy.load(path)` reads without
/// `allow_pickle`, as RH20T's `calib/<ts>/tcp.npy` is. `data` is row-major, `shape`'s
/// product long.
pub fn write_f64(shape: &[usize], data: &[f64]) -> Vec<u8> {
    debug_assert_eq!(shape.iter().product::<usize>(), data.len());
    let mut out = header("<f8", shape);
    for v in data {
        out.extend_from_slice(&v.to_le_bytes());
    }
    out
}

/// An npy file that `numpy.load(path, allow_pickle=True).item()` turns into `value`.
pub fn write_object(value: &Value) -> Vec<u8> {
    let mut out = header("|O", &[]);
    let holder = Value::Array(Array {
        shape: Vec::new(),
        data: ArrayData::Object(vec![value.clone()]),
    });
    out.extend_from_slice(&to_pickle(&holder));
    out
}

struct Header {
    descr: String,
    fortran_order: bool,
    shape: Vec<usize>,
}

fn parse_header(text: &str) -> Result<Header, NpyError> {
    let bad = |what: &str| NpyError::Format(format!("header {text:?}: {what}"));
    let field = |name: &str| -> Result<&str, NpyError> {
        let key = format!("'{name}':");
        let start = text.find(&key).ok_or_else(|| bad(&format!("no {name}")))? + key.len();
        Ok(text[start..].trim_start())
    };
    let descr_text = field("descr")?;
    let descr = descr_text
        .strip_prefix('\'')
        .and_then(|rest| rest.split('\'').next())
        .ok_or_else(|| bad("descr is not a string"))?
        .to_string();
    let fortran_order = field("fortran_order")?.starts_with("True");
    let shape_text = field("shape")?;
    let inner = shape_text
        .strip_prefix('(')
        .and_then(|rest| rest.split(')').next())
        .ok_or_else(|| bad("shape is not a tuple"))?;
    let shape = inner
        .split(',')
        .map(str::trim)
        .filter(|s| !s.is_empty())
        .map(|s| {
            s.parse::<usize>()
                .map_err(|_| bad("shape has a non-integer"))
        })
        .collect::<Result<Vec<_>, _>>()?;
    Ok(Header {
        descr,
        fortran_order,
        shape,
    })
}

/// The element count of `shape`, or an error when the product overflows.
pub(crate) fn element_count(shape: &[usize]) -> Result<usize, String> {
    shape.iter().try_fold(1usize, |n, &d| {
        n.checked_mul(d)
            .ok_or_else(|| format!("shape {shape:?} has more elements than memory can address"))
    })
}

/// Decodes raw array data of NumPy type `descr`: every numeric dtype NumPy writes (booleans,
/// signed and unsigned integers of 1-8 bytes, half, single and double floats), little or big
/// endian. Narrow integers widen losslessly (i1, i2 to i32; u4 to i64); u8 values above
/// i64::MAX are an error; f2 widens to f32.
pub(crate) fn decode_raw(descr: &str, bytes: &[u8], count: usize) -> Result<ArrayData, String> {
    let (order, kind) = match descr.as_bytes().first() {
        Some(b'<' | b'>' | b'|' | b'=') => (descr.as_bytes()[0], &descr[1..]),
        _ => (b'<', descr),
    };
    let big = order == b'>';
    let need = |size: usize| {
        let total = size
            .checked_mul(count)
            .ok_or_else(|| format!("{descr}: {count} elements overflow the byte count"))?;
        if bytes.len() < total {
            Err(format!(
                "{descr} data has {} bytes, {count} elements need {total}",
                bytes.len()
            ))
        } else {
            Ok(&bytes[..total])
        }
    };
    macro_rules! numbers {
        ($t:ty, $size:expr) => {
            need($size)?.chunks_exact($size).map(|c| {
                let c: [u8; $size] = c.try_into().expect("chunk size");
                if big {
                    <$t>::from_be_bytes(c)
                } else {
                    <$t>::from_le_bytes(c)
                }
            })
        };
    }
    Ok(match kind {
        "f8" => ArrayData::F64(numbers!(f64, 8).collect()),
        "f4" => ArrayData::F32(numbers!(f32, 4).collect()),
        "f2" => ArrayData::F32(
            numbers!(u16, 2)
                .map(|b| half::f16::from_bits(b).to_f32())
                .collect(),
        ),
        "i8" => ArrayData::I64(numbers!(i64, 8).collect()),
        "i4" => ArrayData::I32(numbers!(i32, 4).collect()),
        "i2" => ArrayData::I32(numbers!(i16, 2).map(i32::from).collect()),
        "i1" => ArrayData::I32(need(1)?.iter().map(|&b| i32::from(b as i8)).collect()),
        "u8" => ArrayData::I64(
            numbers!(u64, 8)
                .map(|v| {
                    i64::try_from(v).map_err(|_| format!("{descr} value {v} exceeds i64::MAX"))
                })
                .collect::<Result<_, _>>()?,
        ),
        "u4" => ArrayData::I64(numbers!(u32, 4).map(i64::from).collect()),
        "u2" => ArrayData::U16(numbers!(u16, 2).collect()),
        "u1" => ArrayData::U8(need(1)?.to_vec()),
        "b1" | "?" => ArrayData::Bool(need(1)?.iter().map(|&b| b != 0).collect()),
        _ => return Err(format!("unsupported dtype {descr}")),
    })
}

/// Reads an npy file: an object array gives its single element (what `.item()` returns), or the
/// array itself when it has several; a numeric array gives [`Value::Array`].
pub fn read(bytes: &[u8]) -> Result<Value, NpyError> {
    if bytes.len() < 10 || &bytes[..6] != MAGIC {
        return Err(NpyError::Format("missing the \\x93NUMPY magic".into()));
    }
    let (header_len, start) = match bytes[6] {
        1 => (
            usize::from(u16::from_le_bytes([bytes[8], bytes[9]])),
            10usize,
        ),
        2 | 3 if bytes.len() >= 12 => (
            u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]) as usize,
            12,
        ),
        version => {
            return Err(NpyError::Format(format!(
                "unsupported npy version {version}"
            )));
        }
    };
    let end = start.saturating_add(header_len);
    if bytes.len() < end {
        return Err(NpyError::Format("truncated header".into()));
    }
    let text = String::from_utf8_lossy(&bytes[start..end]);
    let header = parse_header(&text)?;
    let payload = &bytes[end..];
    if header.descr == "|O" || header.descr == "O" {
        let value = from_pickle(payload)?;
        return Ok(match value {
            Value::Array(Array {
                data: ArrayData::Object(mut items),
                shape,
            }) if element_count(&shape) == Ok(1) && items.len() == 1 => items.remove(0),
            other => other,
        });
    }
    if header.fortran_order && header.shape.len() > 1 {
        return Err(NpyError::Format(
            "Fortran-ordered arrays are not supported".into(),
        ));
    }
    let count = element_count(&header.shape).map_err(NpyError::Format)?;
    let data = decode_raw(&header.descr, payload, count).map_err(NpyError::Format)?;
    Ok(Value::Array(Array {
        shape: header.shape,
        data,
    }))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn header_is_numpy_shaped_and_aligned() {
        let bytes = write_object(&Value::None);
        let header_len = usize::from(u16::from_le_bytes([bytes[8], bytes[9]]));
        assert_eq!((10 + header_len) % 64, 0);
        let text = std::str::from_utf8(&bytes[10..10 + header_len]).unwrap();
        // What numpy 1.24 writes for np.save(f, np.array(obj, dtype=object)).
        assert!(text.starts_with("{'descr': '|O', 'fortran_order': False, 'shape': (), }"));
        assert!(text.ends_with('\n'));
    }

    #[test]
    fn values_round_trip() {
        let value = Value::dict([
            (
                "color",
                Value::List(vec![Value::Int(1_629_448_209_593), Value::Int(-3)]),
            ),
            (
                "tcp",
                Value::Array(Array::f64(
                    vec![1, 7],
                    vec![0.1, 0.2, 0.3, 1.0, 0.0, 0.0, 0.0],
                )),
            ),
            (
                "depth",
                Value::Array(Array {
                    shape: vec![2, 2],
                    data: ArrayData::U16(vec![1, 2, 65535, 0]),
                }),
            ),
            ("name", Value::str("cam_104122061850")),
            ("none", Value::None),
            (
                "flags",
                Value::Tuple(vec![
                    Value::Bool(true),
                    Value::Bool(false),
                    Value::Float(-2.5),
                ]),
            ),
            ("big", Value::Int(i64::MAX)),
            (
                "nested",
                Value::Dict(vec![(Value::Int(7), Value::Bytes(vec![0, 255]))]),
            ),
        ]);
        let bytes = write_object(&value);
        assert_eq!(read(&bytes).unwrap(), value);
    }

    #[test]
    fn unknown_globals_are_refused() {
        // PROTO 2, GLOBAL 'os system', STOP: must not be executed or accepted.
        let pickle = b"\x80\x02cos\nsystem\n.";
        let error = from_pickle(pickle).unwrap_err();
        assert!(error.to_string().contains("os.system"), "{error}");
    }
}
