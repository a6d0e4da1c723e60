//! Issue 10: the npy/pickle reader reads files from strangers. Overflowing length fields,
//! negative or overflowing shapes and exponential memo expansion are errors, never panics or
//! unbounded allocations; arbitrary and mutated real bytes never panic (property tests).

use alignsim::formats::npy::{self, Array, ArrayData, Value};
use proptest::prelude::*;

const PROTO: u8 = 0x80;
const STOP: u8 = b'.';
const MARK: u8 = b'(';
const EMPTY_LIST: u8 = b']';
const LIST: u8 = b'l';
const APPEND: u8 = b'a';
const BINPUT: u8 = b'q';
const BINGET: u8 = b'h';
const BINBYTES8: u8 = 0x8e;
const BINUNICODE8: u8 = 0x8d;
const BININT: u8 = b'J';
const BININT1: u8 = b'K';
const TUPLE3: u8 = 0x87;
const REDUCE: u8 = b'R';
const GLOBAL: u8 = b'c';
const SHORT_BINUNICODE: u8 = 0x8c;
const SHORT_BINBYTES: u8 = b'C';
const NEWFALSE: u8 = 0x89;
const NEWTRUE: u8 = 0x88;
const TUPLE: u8 = b't';
const BUILD: u8 = b'b';
const NONE: u8 = b'N';

fn text(out: &mut Vec<u8>, s: &str) {
    out.push(SHORT_BINUNICODE);
    out.push(s.len() as u8);
    out.extend_from_slice(s.as_bytes());
}

/// `numpy._core.numeric._frombuffer(bytes, dtype('<f8'), shape, 'C')` with the given shape
/// entries (BININT, so they may be negative).
fn frombuffer(shape: &[i32], data: &[u8]) -> Vec<u8> {
    let mut p = vec![PROTO, 5, GLOBAL];
    p.extend_from_slice(b"numpy._core.numeric\n_frombuffer\n");
    p.push(MARK);
    p.push(SHORT_BINBYTES);
    p.push(data.len() as u8);
    p.extend_from_slice(data);
    // dtype('f8', False, True), then its state (3, '<', None, None, None, -1, -1, 0).
    p.push(GLOBAL);
    p.extend_from_slice(b"numpy\ndtype\n");
    text(&mut p, "f8");
    p.extend_from_slice(&[NEWFALSE, NEWTRUE, TUPLE3, REDUCE, MARK, BININT1, 3]);
    text(&mut p, "<");
    p.extend_from_slice(&[NONE, NONE, NONE]);
    for v in [-1i32, -1, 0] {
        p.push(BININT);
        p.extend_from_slice(&v.to_le_bytes());
    }
    p.extend_from_slice(&[TUPLE, BUILD, MARK]);
    for &d in shape {
        p.push(BININT);
        p.extend_from_slice(&d.to_le_bytes());
    }
    p.push(TUPLE);
    text(&mut p, "C");
    p.extend_from_slice(&[TUPLE, REDUCE, STOP]);
    p
}

#[test]
fn the_frombuffer_helper_builds_a_readable_array() {
    let data: Vec<u8> = [1.5f64, -2.0]
        .iter()
        .flat_map(|v| v.to_le_bytes())
        .collect();
    let value = npy::from_pickle(&frombuffer(&[2], &data)).unwrap();
    assert_eq!(
        value,
        Value::Array(Array {
            shape: vec![2],
            data: ArrayData::F64(vec![1.5, -2.0])
        })
    );
}

#[test]
fn negative_and_overflowing_shapes_are_errors() {
    let data = [0u8; 16];
    let error = npy::from_pickle(&frombuffer(&[-2], &data))
        .unwrap_err()
        .to_string();
    assert!(error.contains("negative dimension -2"), "{error}");
    let huge = i32::MAX;
    let error = npy::from_pickle(&frombuffer(&[huge, huge, huge], &data))
        .unwrap_err()
        .to_string();
    assert!(error.contains("more elements than memory"), "{error}");
    // Too few bytes for the shape: an error, not a read past the buffer.
    let error = npy::from_pickle(&frombuffer(&[3], &data))
        .unwrap_err()
        .to_string();
    assert!(error.contains("3 elements need 24"), "{error}");
    // The npy header's shape is checked the same way.
    let header =
        "{'descr': '<f8', 'fortran_order': False, 'shape': (4294967296, 4294967296, 4294967296), }";
    let mut file = b"\x93NUMPY\x01\x00".to_vec();
    file.extend_from_slice(&(header.len() as u16).to_le_bytes());
    file.extend_from_slice(header.as_bytes());
    let error = npy::read(&file).unwrap_err().to_string();
    assert!(error.contains("more elements than memory"), "{error}");
}

#[test]
fn length_fields_that_overflow_are_errors() {
    for op in [BINBYTES8, BINUNICODE8] {
        let mut p = vec![PROTO, 4, op];
        p.extend_from_slice(&u64::MAX.to_le_bytes());
        p.extend_from_slice(b"abc.");
        let error = npy::from_pickle(&p).unwrap_err().to_string();
        assert!(error.contains("truncated"), "0x{op:02x}: {error}");
    }
}

#[test]
fn exponential_memo_expansion_is_refused() {
    // m = []; 64 times: m = [m, m]. Python shares the references; a copying reader would
    // need 2^64 list nodes from 400 bytes of input.
    let mut p = vec![PROTO, 4, EMPTY_LIST, BINPUT, 0];
    for _ in 0..64 {
        p.extend_from_slice(&[MARK, BINGET, 0, BINGET, 0, LIST, BINPUT, 0]);
    }
    p.push(STOP);
    let error = npy::from_pickle(&p).unwrap_err().to_string();
    assert!(error.contains("memory limit"), "{error}");
    // A handful of doublings stays within the limit and reads back.
    let mut p = vec![PROTO, 4, EMPTY_LIST, BINPUT, 0];
    for _ in 0..3 {
        p.extend_from_slice(&[MARK, BINGET, 0, BINGET, 0, LIST, BINPUT, 0]);
    }
    p.push(STOP);
    let mut expected = Value::List(vec![]);
    for _ in 0..3 {
        expected = Value::List(vec![expected.clone(), expected]);
    }
    assert_eq!(npy::from_pickle(&p).unwrap(), expected);
}

#[test]
fn deep_nesting_is_refused_before_it_can_overflow_the_stack() {
    // [[[[...]]]] 200,000 levels deep from 400 kB: dropping it recursively would overflow.
    let n = 200_000;
    let mut p = vec![PROTO, 4];
    p.extend(std::iter::repeat_n(EMPTY_LIST, n));
    p.extend(std::iter::repeat_n(APPEND, n - 1));
    p.push(STOP);
    let error = npy::from_pickle(&p).unwrap_err().to_string();
    assert!(error.contains("nested deeper than 256"), "{error}");
    // RH20T's own depth reads fine.
    let mut p = vec![PROTO, 4];
    p.extend(std::iter::repeat_n(EMPTY_LIST, 5));
    p.extend(std::iter::repeat_n(APPEND, 4));
    p.push(STOP);
    assert!(npy::from_pickle(&p).is_ok());
}

/// Approximate heap bytes of a decoded value.
fn size(value: &Value) -> usize {
    32 + match value {
        Value::Str(s) => s.len(),
        Value::Bytes(b) => b.len(),
        Value::List(items) | Value::Tuple(items) => items.iter().map(size).sum(),
        Value::Dict(entries) => entries.iter().map(|(k, v)| size(k) + size(v)).sum(),
        Value::Array(a) => match &a.data {
            ArrayData::Object(items) => items.iter().map(size).sum(),
            other => 8 * other.len(),
        },
        _ => 0,
    }
}

/// A realistic RH20T-shaped object file (what `transformed/tcp.npy` holds) in our writer's
/// bytes, to mutate.
fn real_bytes() -> Vec<u8> {
    let samples: Vec<Value> = (0..6)
        .map(|k| {
            Value::dict([
                ("timestamp", Value::Int(1_629_448_209_593 + 100 * k)),
                (
                    "tcp",
                    Value::Array(Array::f64(vec![7], vec![0.1, 0.2, 0.3, 1.0, 0.0, 0.0, 0.0])),
                ),
                ("flag", Value::Bool(k % 2 == 0)),
            ])
        })
        .collect();
    npy::write_object(&Value::dict([
        ("104122061850", Value::List(samples)),
        ("name", Value::str("cam_104122061850")),
    ]))
}

/// Decoding never panics; what it returns stays within a size proportional to the input.
fn check(bytes: &[u8]) {
    for value in [npy::read(bytes), npy::from_pickle(bytes)]
        .into_iter()
        .flatten()
    {
        assert!(
            size(&value) <= 64 * bytes.len() + (16 << 20),
            "{} bytes decoded from {}",
            size(&value),
            bytes.len()
        );
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 2000, failure_persistence: None, ..ProptestConfig::default() })]

    #[test]
    fn arbitrary_bytes_never_panic(bytes in proptest::collection::vec(any::<u8>(), 0..512)) {
        check(&bytes);
        // Also as a pickle behind a valid npy header and protocol marker.
        let real = real_bytes();
        let header_end = 10 + usize::from(u16::from_le_bytes([real[8], real[9]]));
        let mut framed = real[..header_end].to_vec();
        framed.push(PROTO);
        framed.push(4);
        framed.extend_from_slice(&bytes);
        check(&framed);
    }

    #[test]
    fn mutated_real_bytes_never_panic(
        edits in proptest::collection::vec((any::<prop::sample::Index>(), any::<u8>(), 0u8..3), 1..8)
    ) {
        let mut bytes = real_bytes();
        for (at, byte, kind) in edits {
            let i = at.index(bytes.len());
            match kind {
                0 => bytes[i] = byte,
                1 => bytes.insert(i, byte),
                _ => {
                    bytes.remove(i);
                }
            }
        }
        check(&bytes);
    }
}
