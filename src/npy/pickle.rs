//! A pickle writer (protocol 3, as `np.save` uses) and a non-executing reader for protocols 2-5.

use super::{Array, ArrayData, NpyError, Value, decode_raw};

// Opcodes (Python's pickle.py names).
const PROTO: u8 = 0x80;
const STOP: u8 = b'.';
const MARK: u8 = b'(';
const POP: u8 = b'0';
const POP_MARK: u8 = b'1';
const DUP: u8 = b'2';
const NONE: u8 = b'N';
const NEWTRUE: u8 = 0x88;
const NEWFALSE: u8 = 0x89;
const INT: u8 = b'I';
const BININT: u8 = b'J';
const BININT1: u8 = b'K';
const BININT2: u8 = b'M';
const LONG: u8 = b'L';
const LONG1: u8 = 0x8a;
const LONG4: u8 = 0x8b;
const FLOAT: u8 = b'F';
const BINFLOAT: u8 = b'G';
const STRING: u8 = b'S';
const BINSTRING: u8 = b'T';
const SHORT_BINSTRING: u8 = b'U';
const UNICODE: u8 = b'V';
const BINUNICODE: u8 = b'X';
const SHORT_BINUNICODE: u8 = 0x8c;
const BINUNICODE8: u8 = 0x8d;
const BINBYTES: u8 = b'B';
const SHORT_BINBYTES: u8 = b'C';
const BINBYTES8: u8 = 0x8e;
const BYTEARRAY8: u8 = 0x96;
const EMPTY_LIST: u8 = b']';
const APPEND: u8 = b'a';
const APPENDS: u8 = b'e';
const LIST: u8 = b'l';
const EMPTY_TUPLE: u8 = b')';
const TUPLE: u8 = b't';
const TUPLE1: u8 = 0x85;
const TUPLE2: u8 = 0x86;
const TUPLE3: u8 = 0x87;
const EMPTY_DICT: u8 = b'}';
const DICT: u8 = b'd';
const SETITEM: u8 = b's';
const SETITEMS: u8 = b'u';
const GLOBAL: u8 = b'c';
const STACK_GLOBAL: u8 = 0x93;
const REDUCE: u8 = b'R';
const BUILD: u8 = b'b';
const PUT: u8 = b'p';
const BINPUT: u8 = b'q';
const LONG_BINPUT: u8 = b'r';
const MEMOIZE: u8 = 0x94;
const GET: u8 = b'g';
const BINGET: u8 = b'h';
const LONG_BINGET: u8 = b'j';
const FRAME: u8 = 0x95;

/// Module NumPy 1.x pickles its reconstructors under (NumPy 2 still loads it).
const NUMPY_MULTIARRAY: &str = "numpy.core.multiarray";

struct Writer {
    out: Vec<u8>,
}

impl Writer {
    fn op(&mut self, op: u8) {
        self.out.push(op);
    }

    fn global(&mut self, module: &str, name: &str) {
        self.op(GLOBAL);
        self.out.extend_from_slice(module.as_bytes());
        self.out.push(b'\n');
        self.out.extend_from_slice(name.as_bytes());
        self.out.push(b'\n');
    }

    fn int(&mut self, value: i64) {
        if (0..256).contains(&value) {
            self.op(BININT1);
            self.out.push(value as u8);
        } else if (0..65536).contains(&value) {
            self.op(BININT2);
            self.out.extend_from_slice(&(value as u16).to_le_bytes());
        } else if i32::try_from(value).is_ok() {
            self.op(BININT);
            self.out.extend_from_slice(&(value as i32).to_le_bytes());
        } else {
            // Minimal two's-complement little-endian bytes, as Python writes.
            let bytes = value.to_le_bytes();
            let mut length = 8;
            while length > 1 {
                let top = bytes[length - 1];
                let next_sign = bytes[length - 2] & 0x80;
                if (top == 0 && next_sign == 0) || (top == 0xff && next_sign != 0) {
                    length -= 1;
                } else {
                    break;
                }
            }
            self.op(LONG1);
            self.out.push(length as u8);
            self.out.extend_from_slice(&bytes[..length]);
        }
    }

    fn string(&mut self, value: &str) {
        self.op(BINUNICODE);
        self.out
            .extend_from_slice(&(value.len() as u32).to_le_bytes());
        self.out.extend_from_slice(value.as_bytes());
    }

    fn bytes(&mut self, value: &[u8]) {
        if value.len() < 256 {
            self.op(SHORT_BINBYTES);
            self.out.push(value.len() as u8);
        } else {
            self.op(BINBYTES);
            self.out
                .extend_from_slice(&(value.len() as u32).to_le_bytes());
        }
        self.out.extend_from_slice(value);
    }

    fn tuple(&mut self, items: &[Value]) {
        match items.len() {
            0 => self.op(EMPTY_TUPLE),
            1..=3 => {
                for item in items {
                    self.value(item);
                }
                self.op([TUPLE1, TUPLE2, TUPLE3][items.len() - 1]);
            }
            _ => {
                self.op(MARK);
                for item in items {
                    self.value(item);
                }
                self.op(TUPLE);
            }
        }
    }

    /// `numpy.dtype(descr, False, True)` with its state, as `dtype.__reduce__` gives it.
    fn dtype(&mut self, descr: &str) {
        let (order, kind) = descr.split_at(1);
        let kind = if kind == "O" { "O8" } else { kind };
        self.global("numpy", "dtype");
        self.string(kind);
        self.op(NEWFALSE);
        self.op(NEWTRUE);
        self.op(TUPLE3);
        self.op(REDUCE);
        self.op(MARK);
        self.int(3);
        self.string(order);
        self.op(NONE);
        self.op(NONE);
        self.op(NONE);
        self.int(-1);
        self.int(-1);
        // Flags: object dtypes carry NPY_OBJECT_DTYPE_FLAGS (63).
        self.int(if kind == "O8" { 63 } else { 0 });
        self.op(TUPLE);
        self.op(BUILD);
    }

    /// `ndarray.__reduce__`: `_reconstruct(ndarray, (0,), b'b')` then
    /// `__setstate__((1, shape, dtype, is_fortran, data))`.
    fn array(&mut self, array: &Array) {
        self.global(NUMPY_MULTIARRAY, "_reconstruct");
        self.global("numpy", "ndarray");
        self.int(0);
        self.op(TUPLE1);
        self.bytes(b"b");
        self.op(TUPLE3);
        self.op(REDUCE);
        self.op(MARK);
        self.int(1);
        let shape: Vec<Value> = array.shape.iter().map(|&n| Value::Int(n as i64)).collect();
        self.tuple(&shape);
        self.dtype(array.data.descr());
        self.op(NEWFALSE);
        let raw: Vec<u8> = match &array.data {
            ArrayData::F64(v) => v.iter().flat_map(|x| x.to_le_bytes()).collect(),
            ArrayData::F32(v) => v.iter().flat_map(|x| x.to_le_bytes()).collect(),
            ArrayData::I64(v) => v.iter().flat_map(|x| x.to_le_bytes()).collect(),
            ArrayData::I32(v) => v.iter().flat_map(|x| x.to_le_bytes()).collect(),
            ArrayData::U16(v) => v.iter().flat_map(|x| x.to_le_bytes()).collect(),
            ArrayData::U8(v) => v.clone(),
            ArrayData::Bool(v) => v.iter().map(|&b| u8::from(b)).collect(),
            ArrayData::Object(items) => {
                self.list(items);
                self.op(TUPLE);
                self.op(BUILD);
                return;
            }
        };
        self.bytes(&raw);
        self.op(TUPLE);
        self.op(BUILD);
    }

    fn list(&mut self, items: &[Value]) {
        self.op(EMPTY_LIST);
        if !items.is_empty() {
            self.op(MARK);
            for item in items {
                self.value(item);
            }
            self.op(APPENDS);
        }
    }

    fn value(&mut self, value: &Value) {
        match value {
            Value::None => self.op(NONE),
            Value::Bool(true) => self.op(NEWTRUE),
            Value::Bool(false) => self.op(NEWFALSE),
            Value::Int(v) => self.int(*v),
            Value::Float(v) => {
                self.op(BINFLOAT);
                self.out.extend_from_slice(&v.to_be_bytes());
            }
            Value::Str(s) => self.string(s),
            Value::Bytes(b) => self.bytes(b),
            Value::List(items) => self.list(items),
            Value::Tuple(items) => self.tuple(items),
            Value::Dict(entries) => {
                self.op(EMPTY_DICT);
                if !entries.is_empty() {
                    self.op(MARK);
                    for (key, item) in entries {
                        self.value(key);
                        self.value(item);
                    }
                    self.op(SETITEMS);
                }
            }
            Value::Array(array) => self.array(array),
        }
    }
}

/// Protocol-3 pickle of a value.
pub fn to_pickle(value: &Value) -> Vec<u8> {
    let mut writer = Writer {
        out: vec![PROTO, 3],
    };
    writer.value(value);
    writer.op(STOP);
    writer.out
}

/// What the reader's stack holds: values, marks, and the few callables it knows.
#[derive(Clone, Debug)]
enum Item {
    Value(Value),
    Mark,
    Global(String, String),
    /// `numpy.dtype(...)` before its state: the type string and an object id.
    Dtype(String, usize),
    /// `_reconstruct(ndarray, ...)` before its state, with an object id.
    EmptyArray(usize),
}

struct Reader<'a> {
    data: &'a [u8],
    pos: usize,
    stack: Vec<Item>,
    memo: std::collections::HashMap<usize, Item>,
    /// Ids for objects that BUILD completes later; memo entries of them are completed too, as
    /// Python's memo holds references.
    next_id: usize,
    /// Memo keys holding each not-yet-built object id (so BUILD touches only those).
    unbuilt: std::collections::HashMap<usize, Vec<usize>>,
    /// Bytes the reader may still materialise by copying memo entries or the stack top: a
    /// limit proportional to the input, so a small file cannot expand exponentially.
    budget: usize,
}

/// Bytes a reader may materialise per input byte, on top of [`BUDGET_BASE`].
const BUDGET_PER_BYTE: usize = 64;
/// Bytes a reader may always materialise.
const BUDGET_BASE: usize = 16 << 20;

/// Containers may nest this deep (RH20T files nest 3-4 levels); deeper input is refused, so
/// neither the reader nor dropping its result can exhaust the call stack.
const MAX_DEPTH: usize = 256;

/// Whether `value` nests deeper than `limit` containers (stops looking at the limit).
fn deeper_than(value: &Value, limit: usize) -> bool {
    match value {
        Value::List(items)
        | Value::Tuple(items)
        | Value::Array(Array {
            data: ArrayData::Object(items),
            ..
        }) => limit == 0 || items.iter().any(|c| deeper_than(c, limit - 1)),
        Value::Dict(entries) => {
            limit == 0
                || entries
                    .iter()
                    .any(|(k, v)| deeper_than(k, limit - 1) || deeper_than(v, limit - 1))
        }
        _ => false,
    }
}

/// Approximate heap bytes of a value (what copying it costs).
fn approx_bytes(value: &Value) -> usize {
    const NODE: usize = 32;
    NODE + match value {
        Value::Str(s) => s.len(),
        Value::Bytes(b) => b.len(),
        Value::List(items) | Value::Tuple(items) => items.iter().map(approx_bytes).sum(),
        Value::Dict(entries) => entries
            .iter()
            .map(|(k, v)| approx_bytes(k) + approx_bytes(v))
            .sum(),
        Value::Array(a) => {
            8 * a.shape.len()
                + match &a.data {
                    ArrayData::Object(items) => items.iter().map(approx_bytes).sum(),
                    other => other.len() * 8,
                }
        }
        _ => 0,
    }
}

fn item_bytes(item: &Item) -> usize {
    match item {
        Item::Value(v) => approx_bytes(v),
        Item::Global(m, n) => 32 + m.len() + n.len(),
        Item::Dtype(d, _) => 32 + d.len(),
        Item::Mark | Item::EmptyArray(_) => 32,
    }
}

fn is_numpy_multiarray(module: &str) -> bool {
    matches!(module, "numpy.core.multiarray" | "numpy._core.multiarray")
}

fn is_numpy_numeric(module: &str) -> bool {
    matches!(module, "numpy.core.numeric" | "numpy._core.numeric")
}

/// The type string a reconstructed dtype travels as (see `Reader::build`).
fn dtype_descr(value: &Value) -> Option<&str> {
    match value {
        Value::Array(Array {
            data: ArrayData::Object(d),
            ..
        }) => match d.first() {
            Some(Value::Str(s)) => Some(s),
            _ => None,
        },
        _ => None,
    }
}

impl<'a> Reader<'a> {
    fn error(&self, message: impl Into<String>) -> NpyError {
        NpyError::Pickle {
            offset: self.pos,
            message: message.into(),
        }
    }

    fn take(&mut self, n: usize) -> Result<&'a [u8], NpyError> {
        if n > self.data.len() - self.pos {
            return Err(self.error(format!("truncated: {n} more bytes expected")));
        }
        let bytes = &self.data[self.pos..self.pos + n];
        self.pos += n;
        Ok(bytes)
    }

    fn u8(&mut self) -> Result<u8, NpyError> {
        Ok(self.take(1)?[0])
    }

    fn u32(&mut self) -> Result<usize, NpyError> {
        Ok(u32::from_le_bytes(self.take(4)?.try_into().expect("4 bytes")) as usize)
    }

    fn u64(&mut self) -> Result<usize, NpyError> {
        Ok(u64::from_le_bytes(self.take(8)?.try_into().expect("8 bytes")) as usize)
    }

    fn line(&mut self) -> Result<&'a str, NpyError> {
        let rest = &self.data[self.pos..];
        let end = rest
            .iter()
            .position(|&b| b == b'\n')
            .ok_or_else(|| self.error("unterminated text line"))?;
        self.pos += end + 1;
        std::str::from_utf8(&rest[..end]).map_err(|_| self.error("text line is not UTF-8"))
    }

    fn utf8(&self, bytes: &[u8]) -> Result<String, NpyError> {
        String::from_utf8(bytes.to_vec()).map_err(|_| self.error("string is not UTF-8"))
    }

    fn push(&mut self, value: Value) {
        self.stack.push(Item::Value(value));
    }

    /// A copy of `item` (a memo entry or the stack top), paid from the budget.
    fn copy(&mut self, item: &Item) -> Result<Item, NpyError> {
        let cost = item_bytes(item);
        if cost > self.budget {
            return Err(self.error(format!(
                "copying a memoised object of ~{cost} bytes exceeds the memory limit for a \
                 {}-byte pickle",
                self.data.len()
            )));
        }
        self.budget -= cost;
        Ok(item.clone())
    }

    /// A copy of the stack top, paid from the budget.
    fn copy_top(&mut self) -> Result<Item, NpyError> {
        let top = self
            .stack
            .last()
            .cloned()
            .ok_or_else(|| self.error("stack underflow"))?;
        self.copy(&top)
    }

    /// A shape from a pickled list: non-negative entries whose product fits in memory.
    fn shape(&self, value: &Value) -> Result<(Vec<usize>, usize), NpyError> {
        let shape: Vec<usize> = value
            .as_list()
            .ok_or_else(|| self.error("ndarray shape is not a tuple"))?
            .iter()
            .map(|d| match d.as_i64() {
                Some(n) if n >= 0 => usize::try_from(n).map_err(|_| self.error("shape entry")),
                Some(n) => Err(self.error(format!("negative dimension {n} in an array shape"))),
                None => Err(self.error("ndarray shape entry is not an integer")),
            })
            .collect::<Result<_, _>>()?;
        let count = super::element_count(&shape).map_err(|m| self.error(m))?;
        Ok((shape, count))
    }

    fn pop(&mut self) -> Result<Item, NpyError> {
        self.stack
            .pop()
            .ok_or_else(|| self.error("stack underflow"))
    }

    fn pop_value(&mut self) -> Result<Value, NpyError> {
        let item = self.pop()?;
        self.as_value(item)
    }

    /// A stack item used as a value. Known globals passed as arguments (`numpy.ndarray` in
    /// `_reconstruct(ndarray, ...)`) become their dotted name.
    fn as_value(&self, item: Item) -> Result<Value, NpyError> {
        match item {
            Item::Value(v) if deeper_than(&v, MAX_DEPTH) => {
                Err(self.error(format!("containers nested deeper than {MAX_DEPTH} levels")))
            }
            Item::Value(v) => Ok(v),
            Item::Global(module, name) => Ok(Value::Str(format!("{module}.{name}"))),
            other => Err(self.error(format!("expected a value, found {other:?}"))),
        }
    }

    /// Items above the topmost mark, removing the mark.
    fn pop_to_mark(&mut self) -> Result<Vec<Item>, NpyError> {
        let mark = self
            .stack
            .iter()
            .rposition(|i| matches!(i, Item::Mark))
            .ok_or_else(|| self.error("no mark on the stack"))?;
        let items = self.stack.split_off(mark + 1);
        self.stack.pop();
        Ok(items)
    }

    fn values(&self, items: Vec<Item>) -> Result<Vec<Value>, NpyError> {
        items.into_iter().map(|item| self.as_value(item)).collect()
    }

    fn top_mut(&mut self) -> Result<&mut Item, NpyError> {
        let pos = self.pos;
        self.stack.last_mut().ok_or(NpyError::Pickle {
            offset: pos,
            message: "stack underflow".into(),
        })
    }

    fn extend_list(&mut self, items: Vec<Value>) -> Result<(), NpyError> {
        let pos = self.pos;
        match self.top_mut()? {
            Item::Value(Value::List(list)) => {
                list.extend(items);
                Ok(())
            }
            other => Err(NpyError::Pickle {
                offset: pos,
                message: format!("append to {other:?}"),
            }),
        }
    }

    fn set_items(&mut self, items: Vec<Value>) -> Result<(), NpyError> {
        let pos = self.pos;
        if !items.len().is_multiple_of(2) {
            return Err(self.error("odd number of dict items"));
        }
        match self.top_mut()? {
            Item::Value(Value::Dict(entries)) => {
                // Python semantics: a repeated key overwrites in place. String, integer and bool
                // keys (all RH20T uses) are found through a hash index, so a batch of k items
                // on a dict of n keys costs O(n + k) instead of O(n k).
                let mut pairs = Vec::with_capacity(items.len() / 2);
                let mut iter = items.into_iter();
                while let (Some(k), Some(v)) = (iter.next(), iter.next()) {
                    pairs.push((k, v));
                }
                let mut index: Option<std::collections::HashMap<DictKey, usize>> =
                    (entries.len() + pairs.len() > 32).then(|| {
                        entries
                            .iter()
                            .enumerate()
                            .filter_map(|(i, (k, _))| DictKey::of(k).map(|h| (h, i)))
                            .collect()
                    });
                for (k, v) in pairs {
                    let key = index.as_ref().and(DictKey::of(&k));
                    let found = match (&index, &key) {
                        (Some(index), Some(h)) => index.get(h).copied(),
                        _ => entries.iter().position(|(existing, _)| *existing == k),
                    };
                    match found {
                        Some(i) => entries[i].1 = v,
                        None => {
                            if let (Some(index), Some(h)) = (index.as_mut(), key) {
                                index.insert(h, entries.len());
                            }
                            entries.push((k, v));
                        }
                    }
                }
                Ok(())
            }
            other => Err(NpyError::Pickle {
                offset: pos,
                message: format!("set item on {other:?}"),
            }),
        }
    }

    fn reduce(&mut self) -> Result<(), NpyError> {
        let args = match self.pop_value()? {
            Value::Tuple(args) => args,
            other => return Err(self.error(format!("REDUCE arguments are a {}", other.kind()))),
        };
        let Item::Global(module, name) = self.pop()? else {
            return Err(self.error("REDUCE on something that is not a known callable"));
        };
        let item = match (module.as_str(), name.as_str()) {
            (m, "_reconstruct") if is_numpy_multiarray(m) => {
                self.next_id += 1;
                Item::EmptyArray(self.next_id)
            }
            ("numpy", "dtype") => match args.first() {
                Some(Value::Str(descr)) => {
                    self.next_id += 1;
                    Item::Dtype(descr.clone(), self.next_id)
                }
                _ => return Err(self.error("numpy.dtype without a type string")),
            },
            (m, "scalar") if is_numpy_multiarray(m) => {
                let (Some(descr), Some(Value::Bytes(raw))) =
                    (args.first().and_then(dtype_descr), args.get(1))
                else {
                    return Err(self.error("numpy scalar needs (dtype, bytes)"));
                };
                let data = decode_raw(descr, raw, 1).map_err(|m| self.error(m))?;
                Item::Value(match data {
                    ArrayData::F64(v) => Value::Float(v[0]),
                    ArrayData::F32(v) => Value::Float(f64::from(v[0])),
                    ArrayData::I64(v) => Value::Int(v[0]),
                    ArrayData::I32(v) => Value::Int(i64::from(v[0])),
                    ArrayData::U16(v) => Value::Int(i64::from(v[0])),
                    ArrayData::U8(v) => Value::Int(i64::from(v[0])),
                    ArrayData::Bool(v) => Value::Bool(v[0]),
                    ArrayData::Object(_) => return Err(self.error("object scalar")),
                })
            }
            // Protocol 5 with in-band buffers: _frombuffer(buffer, dtype, shape, order).
            (m, "_frombuffer") if is_numpy_numeric(m) => {
                let (Some(Value::Bytes(raw)), Some(descr), Some(shape)) = (
                    args.first(),
                    args.get(1).and_then(dtype_descr),
                    args.get(2).and_then(Value::as_list),
                ) else {
                    return Err(self.error("_frombuffer needs (buffer, dtype, shape, order)"));
                };
                let (shape, count) = self.shape(&Value::List(shape.to_vec()))?;
                if matches!(args.get(3), Some(Value::Str(order)) if order == "F") && shape.len() > 1
                {
                    return Err(self.error("Fortran-ordered arrays are not supported"));
                }
                let data = decode_raw(descr, raw, count).map_err(|m| self.error(m))?;
                Item::Value(Value::Array(Array { shape, data }))
            }
            // Protocol-2 pickles spell bytes as _codecs.encode(text, 'latin1').
            ("_codecs", "encode") => match args.first() {
                Some(Value::Str(text)) => {
                    Item::Value(Value::Bytes(text.chars().map(|c| c as u32 as u8).collect()))
                }
                _ => return Err(self.error("_codecs.encode without text")),
            },
            _ => return Err(self.error(format!("{module}.{name} is not allowed"))),
        };
        self.stack.push(item);
        Ok(())
    }

    fn build(&mut self) -> Result<(), NpyError> {
        let state = self.pop_value()?;
        let target = self.pop()?;
        let id = match target {
            Item::Dtype(_, id) | Item::EmptyArray(id) => Some(id),
            _ => None,
        };
        let item = match target {
            Item::Dtype(kind, _) => {
                let order = match &state {
                    Value::Tuple(fields) => match fields.get(1) {
                        Some(Value::Str(order)) => order.clone(),
                        _ => "|".into(),
                    },
                    _ => "|".into(),
                };
                let kind = if kind == "O8" { "O".to_string() } else { kind };
                // The dtype travels as a one-element object array holding its descr.
                Item::Value(Value::Array(Array {
                    shape: vec![],
                    data: ArrayData::Object(vec![Value::Str(format!(
                        "{}{kind}",
                        if order == "=" { "<" } else { &order }
                    ))]),
                }))
            }
            Item::EmptyArray(_) => {
                let Value::Tuple(fields) = state else {
                    return Err(self.error("ndarray state is not a tuple"));
                };
                let [_version, shape, dtype, fortran, data] = fields.as_slice() else {
                    return Err(self.error(format!(
                        "ndarray state has {} fields, expected 5",
                        fields.len()
                    )));
                };
                let (shape, count) = self.shape(shape)?;
                let descr = dtype_descr(dtype)
                    .ok_or_else(|| self.error("ndarray dtype"))?
                    .to_string();
                if matches!(fortran, Value::Bool(true)) && shape.len() > 1 {
                    return Err(self.error("Fortran-ordered arrays are not supported"));
                }
                let data = match data {
                    Value::List(items) if descr.ends_with('O') => ArrayData::Object(items.clone()),
                    Value::Bytes(raw) => {
                        decode_raw(&descr, raw, count).map_err(|m| self.error(m))?
                    }
                    other => return Err(self.error(format!("ndarray data is a {}", other.kind()))),
                };
                Item::Value(Value::Array(Array { shape, data }))
            }
            other => return Err(self.error(format!("BUILD on {other:?}"))),
        };
        for key in id
            .and_then(|id| self.unbuilt.remove(&id))
            .unwrap_or_default()
        {
            self.memo.insert(key, item.clone());
        }
        self.stack.push(item);
        Ok(())
    }

    /// Stores the stack top under `key` (a memo entry costs what copying it would).
    fn memoize(&mut self, key: usize) -> Result<(), NpyError> {
        let top = self.copy_top()?;
        if let Item::Dtype(_, id) | Item::EmptyArray(id) = top {
            self.unbuilt.entry(id).or_default().push(key);
        }
        self.memo.insert(key, top);
        Ok(())
    }

    fn run(mut self) -> Result<Value, NpyError> {
        loop {
            let op = self.u8()?;
            match op {
                PROTO => {
                    let version = self.u8()?;
                    if !(2..=5).contains(&version) {
                        return Err(
                            self.error(format!("pickle protocol {version} (2 to 5 supported)"))
                        );
                    }
                }
                FRAME => {
                    self.take(8)?;
                }
                STOP => return self.pop_value(),
                MARK => self.stack.push(Item::Mark),
                POP => {
                    self.pop()?;
                }
                POP_MARK => {
                    self.pop_to_mark()?;
                }
                DUP => {
                    let top = self.copy_top()?;
                    self.stack.push(top);
                }
                NONE => self.push(Value::None),
                NEWTRUE => self.push(Value::Bool(true)),
                NEWFALSE => self.push(Value::Bool(false)),
                BININT => {
                    let v = i32::from_le_bytes(self.take(4)?.try_into().expect("4 bytes"));
                    self.push(Value::Int(i64::from(v)));
                }
                BININT1 => {
                    let v = self.u8()?;
                    self.push(Value::Int(i64::from(v)));
                }
                BININT2 => {
                    let v = u16::from_le_bytes(self.take(2)?.try_into().expect("2 bytes"));
                    self.push(Value::Int(i64::from(v)));
                }
                LONG1 | LONG4 => {
                    let n = if op == LONG1 {
                        usize::from(self.u8()?)
                    } else {
                        self.u32()?
                    };
                    let bytes = self.take(n)?;
                    if n > 8 {
                        return Err(self.error("integer wider than 64 bits"));
                    }
                    let negative = bytes.last().is_some_and(|b| b & 0x80 != 0);
                    let mut full = [if negative { 0xff } else { 0 }; 8];
                    full[..n].copy_from_slice(bytes);
                    self.push(Value::Int(i64::from_le_bytes(full)));
                }
                INT | LONG => {
                    let text = self.line()?.trim_end_matches('L');
                    let value = match text {
                        "01" => Value::Bool(true),
                        "00" => Value::Bool(false),
                        t => Value::Int(
                            t.parse()
                                .map_err(|_| self.error(format!("bad integer {t:?}")))?,
                        ),
                    };
                    self.push(value);
                }
                FLOAT => {
                    let text = self.line()?;
                    let v = text
                        .parse()
                        .map_err(|_| self.error(format!("bad float {text:?}")))?;
                    self.push(Value::Float(v));
                }
                BINFLOAT => {
                    let v = f64::from_be_bytes(self.take(8)?.try_into().expect("8 bytes"));
                    self.push(Value::Float(v));
                }
                BINUNICODE | SHORT_BINUNICODE | BINUNICODE8 => {
                    let n = match op {
                        SHORT_BINUNICODE => usize::from(self.u8()?),
                        BINUNICODE => self.u32()?,
                        _ => self.u64()?,
                    };
                    let bytes = self.take(n)?;
                    let text = self.utf8(bytes)?;
                    self.push(Value::Str(text));
                }
                UNICODE => {
                    let text = self.line()?.to_string();
                    self.push(Value::Str(text));
                }
                // Python 2 byte strings: latin-1 text.
                BINSTRING | SHORT_BINSTRING => {
                    let n = if op == SHORT_BINSTRING {
                        usize::from(self.u8()?)
                    } else {
                        self.u32()?
                    };
                    let bytes = self.take(n)?;
                    self.push(Value::Str(bytes.iter().map(|&b| char::from(b)).collect()));
                }
                STRING => {
                    let text = self
                        .line()?
                        .trim_matches(|c| c == '\'' || c == '"')
                        .to_string();
                    self.push(Value::Str(text));
                }
                BINBYTES | SHORT_BINBYTES | BINBYTES8 | BYTEARRAY8 => {
                    let n = match op {
                        SHORT_BINBYTES => usize::from(self.u8()?),
                        BINBYTES => self.u32()?,
                        _ => self.u64()?,
                    };
                    let bytes = self.take(n)?.to_vec();
                    self.push(Value::Bytes(bytes));
                }
                EMPTY_LIST => self.push(Value::List(Vec::new())),
                LIST => {
                    let items = self.pop_to_mark()?;
                    let values = self.values(items)?;
                    self.push(Value::List(values));
                }
                APPEND => {
                    let v = self.pop_value()?;
                    self.extend_list(vec![v])?;
                }
                APPENDS => {
                    let items = self.pop_to_mark()?;
                    let values = self.values(items)?;
                    self.extend_list(values)?;
                }
                EMPTY_TUPLE => self.push(Value::Tuple(Vec::new())),
                TUPLE1 | TUPLE2 | TUPLE3 => {
                    let n = usize::from(op - TUPLE1 + 1);
                    let mut items = Vec::with_capacity(n);
                    for _ in 0..n {
                        items.push(self.pop_value()?);
                    }
                    items.reverse();
                    self.push(Value::Tuple(items));
                }
                TUPLE => {
                    let items = self.pop_to_mark()?;
                    let values = self.values(items)?;
                    self.push(Value::Tuple(values));
                }
                EMPTY_DICT => self.push(Value::Dict(Vec::new())),
                DICT => {
                    let items = self.pop_to_mark()?;
                    let values = self.values(items)?;
                    self.push(Value::Dict(Vec::new()));
                    self.set_items(values)?;
                }
                SETITEM => {
                    let v = self.pop_value()?;
                    let k = self.pop_value()?;
                    self.set_items(vec![k, v])?;
                }
                SETITEMS => {
                    let items = self.pop_to_mark()?;
                    let values = self.values(items)?;
                    self.set_items(values)?;
                }
                GLOBAL => {
                    let module = self.line()?.to_string();
                    let name = self.line()?.to_string();
                    self.stack.push(Item::Global(module, name));
                }
                STACK_GLOBAL => {
                    let name = self.pop_value()?;
                    let module = self.pop_value()?;
                    match (module, name) {
                        (Value::Str(m), Value::Str(n)) => self.stack.push(Item::Global(m, n)),
                        _ => return Err(self.error("STACK_GLOBAL needs two strings")),
                    }
                }
                REDUCE => self.reduce()?,
                BUILD => self.build()?,
                BINPUT | LONG_BINPUT | PUT => {
                    let key = match op {
                        BINPUT => usize::from(self.u8()?),
                        LONG_BINPUT => self.u32()?,
                        _ => self
                            .line()?
                            .parse()
                            .map_err(|_| self.error("bad memo key"))?,
                    };
                    self.memoize(key)?;
                }
                MEMOIZE => self.memoize(self.memo.len())?,
                BINGET | LONG_BINGET | GET => {
                    let key = match op {
                        BINGET => usize::from(self.u8()?),
                        LONG_BINGET => self.u32()?,
                        _ => self
                            .line()?
                            .parse()
                            .map_err(|_| self.error("bad memo key"))?,
                    };
                    let entry = self
                        .memo
                        .get(&key)
                        .cloned()
                        .ok_or_else(|| self.error(format!("memo {key} missing")))?;
                    let item = self.copy(&entry)?;
                    self.stack.push(item);
                }
                // Any other opcode would build or call something this reader does not model
                // (sets, persistent ids, out-of-band buffers, arbitrary objects).
                other => return Err(self.error(format!("unsupported opcode 0x{other:02x}"))),
            }
            if let Some(Item::Global(module, name)) = self.stack.last() {
                let known = (is_numpy_multiarray(module)
                    && (name == "_reconstruct" || name == "scalar"))
                    || (is_numpy_numeric(module) && name == "_frombuffer")
                    || (module == "numpy" && (name == "ndarray" || name == "dtype"))
                    || (module == "_codecs" && name == "encode");
                if !known {
                    return Err(self.error(format!(
                        "the pickle references {module}.{name}, which is not allowed"
                    )));
                }
            }
        }
    }
}

/// Reads a pickle without executing anything.
pub fn from_pickle(data: &[u8]) -> Result<Value, NpyError> {
    Reader {
        data,
        pos: 0,
        stack: Vec::new(),
        memo: Default::default(),
        next_id: 0,
        unbuilt: Default::default(),
        budget: BUDGET_BASE.saturating_add(BUDGET_PER_BYTE.saturating_mul(data.len())),
    }
    .run()
}

/// A dict key that hashes: what [`Value`]'s equality compares for strings, integers and bools.
#[derive(Clone, Debug, PartialEq, Eq, Hash)]
enum DictKey {
    Str(String),
    Int(i64),
    Bool(bool),
}

impl DictKey {
    fn of(value: &Value) -> Option<DictKey> {
        match value {
            Value::Str(s) => Some(DictKey::Str(s.clone())),
            Value::Int(i) => Some(DictKey::Int(*i)),
            Value::Bool(b) => Some(DictKey::Bool(*b)),
            _ => None,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A protocol-2 dict of `n` int keys (value = key) set in one SETITEMS, then `dup` set
    /// again to 99 in a second SETITEMS.
    fn dict_pickle(n: u8, dup: u8) -> Vec<u8> {
        let mut p = vec![0x80, 2, b'}', b'('];
        for i in 0..n {
            p.extend_from_slice(&[b'K', i, b'K', i]);
        }
        p.push(b'u');
        p.extend_from_slice(&[b'(', b'K', dup, b'K', 99, b'u', b'.']);
        p
    }

    #[test]
    fn repeated_dict_keys_overwrite_in_place_on_small_and_indexed_dicts() {
        for n in [5u8, 200] {
            let Value::Dict(entries) = from_pickle(&dict_pickle(n, 3)).unwrap() else {
                panic!("dict")
            };
            assert_eq!(entries.len(), usize::from(n));
            for (i, (k, v)) in entries.iter().enumerate() {
                assert_eq!(*k, Value::Int(i as i64));
                assert_eq!(*v, Value::Int(if i == 3 { 99 } else { i as i64 }));
            }
        }
    }
}
