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

/// A node of the object graph a pickle builds. Containers refer to their children by index, so
/// the memo, DUP and repeated references share one node as Python's memo shares one object:
/// an APPEND, SETITEMS or BUILD after a PUT is seen through every reference, and a reference
/// costs an index, never a copy.
#[derive(Debug)]
enum Node {
    /// A scalar, string, bytes or numeric array.
    Leaf(Value),
    List(Vec<usize>),
    Tuple(Vec<usize>),
    Dict(Dict),
    /// An object-dtype ndarray: its shape and element nodes.
    ObjectArray(Vec<usize>, Vec<usize>),
    /// A callable named by GLOBAL or STACK_GLOBAL (only known ones survive an opcode).
    Global(String, String),
    /// `numpy.dtype(...)` before its state: the type string.
    Dtype(String),
    /// `_reconstruct(ndarray, ...)` before its state.
    EmptyArray,
}

#[derive(Debug, Default)]
struct Dict {
    entries: Vec<(usize, usize)>,
    /// Entry positions of the hashable keys, so a batch of k items on a dict of n keys costs
    /// O(k), not O(n k).
    index: std::collections::HashMap<DictKey, usize>,
}

/// What the reader's stack holds: graph nodes and marks.
#[derive(Clone, Copy, Debug)]
enum Item {
    Node(usize),
    Mark,
}

struct Reader<'a> {
    data: &'a [u8],
    pos: usize,
    stack: Vec<Item>,
    /// Every object the pickle created, in creation order; at most one per opcode, so the
    /// graph grows linearly with the input.
    nodes: Vec<Node>,
    memo: std::collections::HashMap<usize, usize>,
    /// Bytes the reader may still produce beyond what it reads (decoded arrays and the tree
    /// handed back, where a shared node is written out once per reference): a limit
    /// proportional to the input, so a small file cannot expand exponentially.
    budget: usize,
}

/// Bytes a reader may produce per input byte, on top of [`BUDGET_BASE`].
const BUDGET_PER_BYTE: usize = 64;
/// Bytes a reader may always produce.
const BUDGET_BASE: usize = 16 << 20;

/// Containers may nest this deep (RH20T files nest 3-4 levels); deeper input is refused, so
/// neither the reader nor dropping its result can exhaust the call stack.
const MAX_DEPTH: usize = 256;

/// Approximate heap bytes of a leaf value (what writing it out costs).
fn leaf_bytes(value: &Value) -> usize {
    32 + match value {
        Value::Str(s) => s.len(),
        Value::Bytes(b) => b.len(),
        Value::Array(a) => 8 * a.shape.len() + 8 * a.data.len(),
        _ => 0,
    }
}

fn is_numpy_multiarray(module: &str) -> bool {
    matches!(module, "numpy.core.multiarray" | "numpy._core.multiarray")
}

fn is_numpy_numeric(module: &str) -> bool {
    matches!(module, "numpy.core.numeric" | "numpy._core.numeric")
}

/// Whether a pickle may name `module.name`: NumPy's reconstructors and the bytes codec.
fn is_known_global(module: &str, name: &str) -> bool {
    (is_numpy_multiarray(module) && (name == "_reconstruct" || name == "scalar"))
        || (is_numpy_numeric(module) && name == "_frombuffer")
        || (module == "numpy" && (name == "ndarray" || name == "dtype"))
        || (module == "_codecs" && name == "encode")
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

    /// Pays `cost` bytes of output from the budget.
    fn charge(&self, budget: &mut usize, cost: usize) -> Result<(), NpyError> {
        if cost > *budget {
            return Err(self.error(format!(
                "the pickle expands past the memory limit for a {}-byte input (shared \
                 references written out, or arrays decoded, once per use)",
                self.data.len()
            )));
        }
        *budget -= cost;
        Ok(())
    }

    fn spend(&mut self, cost: usize) -> Result<(), NpyError> {
        let mut budget = self.budget;
        self.charge(&mut budget, cost)?;
        self.budget = budget;
        Ok(())
    }

    fn new_node(&mut self, node: Node) -> usize {
        self.nodes.push(node);
        self.nodes.len() - 1
    }

    fn push(&mut self, value: Value) {
        let id = self.new_node(Node::Leaf(value));
        self.stack.push(Item::Node(id));
    }

    fn push_node(&mut self, node: Node) {
        let id = self.new_node(node);
        self.stack.push(Item::Node(id));
    }

    fn describe(&self, id: usize) -> String {
        match &self.nodes[id] {
            Node::Leaf(v) => v.kind().to_string(),
            Node::List(_) => "list".into(),
            Node::Tuple(_) => "tuple".into(),
            Node::Dict(_) => "dict".into(),
            Node::ObjectArray(..) => "ndarray".into(),
            Node::Global(m, n) => format!("{m}.{n}"),
            Node::Dtype(_) => "numpy.dtype before its state".into(),
            Node::EmptyArray => "ndarray before its state".into(),
        }
    }

    fn pop(&mut self) -> Result<Item, NpyError> {
        self.stack
            .pop()
            .ok_or_else(|| self.error("stack underflow"))
    }

    fn pop_node(&mut self) -> Result<usize, NpyError> {
        match self.pop()? {
            Item::Node(id) => Ok(id),
            Item::Mark => Err(self.error("expected an object, found a mark")),
        }
    }

    fn top_node(&self) -> Result<usize, NpyError> {
        match self.stack.last() {
            Some(Item::Node(id)) => Ok(*id),
            Some(Item::Mark) => Err(self.error("expected an object, found a mark")),
            None => Err(self.error("stack underflow")),
        }
    }

    /// Nodes above the topmost mark, removing the mark.
    fn pop_to_mark(&mut self) -> Result<Vec<usize>, NpyError> {
        let mark = self
            .stack
            .iter()
            .rposition(|i| matches!(i, Item::Mark))
            .ok_or_else(|| self.error("no mark on the stack"))?;
        let items = self.stack.split_off(mark + 1);
        self.stack.pop();
        Ok(items
            .into_iter()
            .map(|item| match item {
                Item::Node(id) => id,
                Item::Mark => unreachable!("the topmost mark was split off"),
            })
            .collect())
    }

    fn leaf(&self, id: usize) -> Option<&Value> {
        match &self.nodes[id] {
            Node::Leaf(v) => Some(v),
            _ => None,
        }
    }

    fn str_of(&self, id: usize) -> Option<&str> {
        match self.leaf(id) {
            Some(Value::Str(s)) => Some(s),
            _ => None,
        }
    }

    fn bytes_of(&self, id: usize) -> Option<&[u8]> {
        match self.leaf(id) {
            Some(Value::Bytes(b)) => Some(b),
            _ => None,
        }
    }

    fn descr_of(&self, id: usize) -> Option<&str> {
        self.leaf(id).and_then(dtype_descr)
    }

    fn children(&self, id: usize) -> Option<&[usize]> {
        match &self.nodes[id] {
            Node::List(ids) | Node::Tuple(ids) => Some(ids),
            _ => None,
        }
    }

    /// A shape from a pickled tuple: non-negative entries whose product fits in memory.
    fn shape(&self, id: usize) -> Result<(Vec<usize>, usize), NpyError> {
        let shape: Vec<usize> = self
            .children(id)
            .ok_or_else(|| self.error("ndarray shape is not a tuple"))?
            .iter()
            .map(|&d| match self.leaf(d).and_then(Value::as_i64) {
                Some(n) if n >= 0 => usize::try_from(n).map_err(|_| self.error("shape entry")),
                Some(n) => Err(self.error(format!("negative dimension {n} in an array shape"))),
                None => Err(self.error("ndarray shape entry is not an integer")),
            })
            .collect::<Result<_, _>>()?;
        let count = super::element_count(&shape).map_err(|m| self.error(m))?;
        Ok((shape, count))
    }

    /// Decodes raw array bytes, paying for the elements produced.
    fn decode(&mut self, descr: &str, raw_id: usize, count: usize) -> Result<ArrayData, NpyError> {
        self.spend(count.saturating_mul(8))?;
        let raw = self
            .bytes_of(raw_id)
            .ok_or_else(|| self.error("ndarray data is not bytes"))?;
        decode_raw(descr, raw, count).map_err(|m| self.error(m))
    }

    /// Whether two dict keys are equal as Python compares them (hashable keys are compared
    /// through the index; this covers tuples, floats and None).
    fn same_key(&self, a: usize, b: usize, depth: usize) -> bool {
        if a == b {
            return true;
        }
        match (&self.nodes[a], &self.nodes[b]) {
            (Node::Leaf(x), Node::Leaf(y)) => x == y,
            (Node::Tuple(x), Node::Tuple(y)) => {
                depth < MAX_DEPTH
                    && x.len() == y.len()
                    && x.iter()
                        .zip(y)
                        .all(|(&p, &q)| self.same_key(p, q, depth + 1))
            }
            _ => false,
        }
    }

    fn extend_list(&mut self, items: Vec<usize>) -> Result<(), NpyError> {
        let target = self.top_node()?;
        let description = self.describe(target);
        match &mut self.nodes[target] {
            Node::List(list) => {
                list.extend(items);
                Ok(())
            }
            _ => Err(self.error(format!("append to a {description}"))),
        }
    }

    fn set_items(&mut self, items: Vec<usize>) -> Result<(), NpyError> {
        if !items.len().is_multiple_of(2) {
            return Err(self.error("odd number of dict items"));
        }
        let target = self.top_node()?;
        let Node::Dict(mut dict) = std::mem::replace(&mut self.nodes[target], Node::EmptyArray)
        else {
            let description = self.describe(target);
            return Err(self.error(format!("set item on a {description}")));
        };
        // Python semantics: a repeated key overwrites in place.
        for pair in items.chunks_exact(2) {
            let (k, v) = (pair[0], pair[1]);
            let hashed = self.leaf(k).and_then(DictKey::of);
            let found = match &hashed {
                Some(h) => dict.index.get(h).copied(),
                None => dict
                    .entries
                    .iter()
                    .position(|&(existing, _)| self.same_key(existing, k, 0)),
            };
            match found {
                Some(i) => dict.entries[i].1 = v,
                None => {
                    if let Some(h) = hashed {
                        dict.index.insert(h, dict.entries.len());
                    }
                    dict.entries.push((k, v));
                }
            }
        }
        self.nodes[target] = Node::Dict(dict);
        Ok(())
    }

    fn reduce(&mut self) -> Result<(), NpyError> {
        let args_id = self.pop_node()?;
        let callable = self.pop_node()?;
        let Node::Tuple(args) = &self.nodes[args_id] else {
            return Err(self.error(format!("REDUCE arguments are a {}", self.describe(args_id))));
        };
        let args = args.clone();
        let Node::Global(module, name) = &self.nodes[callable] else {
            return Err(self.error("REDUCE on something that is not a known callable"));
        };
        let (module, name) = (module.clone(), name.clone());
        let arg = |i: usize| args.get(i).copied();
        let node = match (module.as_str(), name.as_str()) {
            (m, "_reconstruct") if is_numpy_multiarray(m) => Node::EmptyArray,
            ("numpy", "dtype") => match arg(0).and_then(|a| self.str_of(a)) {
                Some(descr) => Node::Dtype(descr.to_string()),
                None => return Err(self.error("numpy.dtype without a type string")),
            },
            (m, "scalar") if is_numpy_multiarray(m) => {
                let descr = arg(0).and_then(|a| self.descr_of(a)).map(str::to_string);
                let (Some(descr), Some(raw)) =
                    (descr, arg(1).filter(|&a| self.bytes_of(a).is_some()))
                else {
                    return Err(self.error("numpy scalar needs (dtype, bytes)"));
                };
                Node::Leaf(match self.decode(&descr, raw, 1)? {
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
                let descr = arg(1).and_then(|a| self.descr_of(a)).map(str::to_string);
                let (Some(raw), Some(descr), Some(shape)) = (
                    arg(0).filter(|&a| self.bytes_of(a).is_some()),
                    descr,
                    arg(2).filter(|&a| self.children(a).is_some()),
                ) else {
                    return Err(self.error("_frombuffer needs (buffer, dtype, shape, order)"));
                };
                let (shape, count) = self.shape(shape)?;
                if arg(3).and_then(|a| self.str_of(a)) == Some("F") && shape.len() > 1 {
                    return Err(self.error("Fortran-ordered arrays are not supported"));
                }
                let data = self.decode(&descr, raw, count)?;
                Node::Leaf(Value::Array(Array { shape, data }))
            }
            // Protocol-2 pickles spell bytes as _codecs.encode(text, 'latin1').
            ("_codecs", "encode") => match arg(0).and_then(|a| self.str_of(a)) {
                Some(text) => {
                    let bytes: Vec<u8> = text.chars().map(|c| c as u32 as u8).collect();
                    self.spend(bytes.len())?;
                    Node::Leaf(Value::Bytes(bytes))
                }
                None => return Err(self.error("_codecs.encode without text")),
            },
            _ => return Err(self.error(format!("{module}.{name} is not allowed"))),
        };
        self.push_node(node);
        Ok(())
    }

    /// BUILD: completes a dtype or an ndarray in place, so every reference to it (memo
    /// entries included) sees the built object.
    fn build(&mut self) -> Result<(), NpyError> {
        let state = self.pop_node()?;
        let target = self.pop_node()?;
        let built = match &self.nodes[target] {
            Node::Dtype(kind) => {
                let order = self
                    .children(state)
                    .and_then(|fields| fields.get(1))
                    .and_then(|&f| self.str_of(f))
                    .unwrap_or("|");
                let kind = if kind == "O8" { "O" } else { kind };
                // The dtype travels as a one-element object array holding its descr.
                Node::Leaf(Value::Array(Array {
                    shape: vec![],
                    data: ArrayData::Object(vec![Value::Str(format!(
                        "{}{kind}",
                        if order == "=" { "<" } else { order }
                    ))]),
                }))
            }
            Node::EmptyArray => self.built_array(state)?,
            _ => return Err(self.error(format!("BUILD on a {}", self.describe(target)))),
        };
        self.nodes[target] = built;
        self.stack.push(Item::Node(target));
        Ok(())
    }

    /// An ndarray from its `__setstate__` tuple `(version, shape, dtype, fortran, data)`.
    fn built_array(&mut self, state: usize) -> Result<Node, NpyError> {
        let fields = match &self.nodes[state] {
            Node::Tuple(fields) => fields.clone(),
            _ => return Err(self.error("ndarray state is not a tuple")),
        };
        let &[_version, shape, dtype, fortran, data] = fields.as_slice() else {
            return Err(self.error(format!(
                "ndarray state has {} fields, expected 5",
                fields.len()
            )));
        };
        let (shape, count) = self.shape(shape)?;
        let descr = self
            .descr_of(dtype)
            .ok_or_else(|| self.error("ndarray dtype"))?
            .to_string();
        if matches!(self.leaf(fortran), Some(Value::Bool(true))) && shape.len() > 1 {
            return Err(self.error("Fortran-ordered arrays are not supported"));
        }
        if let (Node::List(items), true) = (&self.nodes[data], descr.ends_with('O')) {
            let items = items.clone();
            self.spend(8 * items.len())?;
            return Ok(Node::ObjectArray(shape, items));
        }
        if self.bytes_of(data).is_none() {
            return Err(self.error(format!("ndarray data is a {}", self.describe(data))));
        }
        let data = self.decode(&descr, data, count)?;
        Ok(Node::Leaf(Value::Array(Array { shape, data })))
    }

    /// Stores the stack top under `key`: a reference, as Python's memo holds.
    fn memoize(&mut self, key: usize) -> Result<(), NpyError> {
        let top = self.top_node()?;
        self.memo.insert(key, top);
        Ok(())
    }

    /// The tree of values under `id`, paying each written-out node from `budget`. `path`
    /// holds the containers being written out, so a container holding itself is an error.
    fn tree(
        &self,
        id: usize,
        path: &mut Vec<usize>,
        budget: &mut usize,
    ) -> Result<Value, NpyError> {
        if path.len() >= MAX_DEPTH {
            return Err(self.error(format!("containers nested deeper than {MAX_DEPTH} levels")));
        }
        if path.contains(&id) {
            return Err(
                self.error("a container holds itself (a cyclic reference has no tree form)")
            );
        }
        let node = &self.nodes[id];
        let cost = match node {
            Node::Leaf(v) => leaf_bytes(v),
            Node::List(ids) | Node::Tuple(ids) => 32 + 8 * ids.len(),
            Node::Dict(d) => 32 + 16 * d.entries.len(),
            Node::ObjectArray(shape, ids) => 32 + 8 * (shape.len() + ids.len()),
            Node::Global(m, n) => 32 + m.len() + n.len(),
            Node::Dtype(_) | Node::EmptyArray => 32,
        };
        self.charge(budget, cost)?;
        path.push(id);
        let value = match node {
            Node::Leaf(v) => v.clone(),
            Node::List(ids) => Value::List(self.trees(ids, path, budget)?),
            Node::Tuple(ids) => Value::Tuple(self.trees(ids, path, budget)?),
            Node::ObjectArray(shape, ids) => Value::Array(Array {
                shape: shape.clone(),
                data: ArrayData::Object(self.trees(ids, path, budget)?),
            }),
            Node::Dict(d) => {
                let mut entries = Vec::with_capacity(d.entries.len());
                for &(k, v) in &d.entries {
                    let key = self.tree(k, path, budget)?;
                    entries.push((key, self.tree(v, path, budget)?));
                }
                Value::Dict(entries)
            }
            // Known globals passed as arguments become their dotted name.
            Node::Global(m, n) => Value::Str(format!("{m}.{n}")),
            Node::Dtype(_) | Node::EmptyArray => {
                return Err(self.error(format!("expected a value, found a {}", self.describe(id))));
            }
        };
        path.pop();
        Ok(value)
    }

    fn trees(
        &self,
        ids: &[usize],
        path: &mut Vec<usize>,
        budget: &mut usize,
    ) -> Result<Vec<Value>, NpyError> {
        ids.iter().map(|&c| self.tree(c, path, budget)).collect()
    }

    // One arm per pickle opcode: the interpreter's dispatch reads best as one `match`.
    #[allow(clippy::too_many_lines)]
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
                STOP => {
                    let root = self.pop_node()?;
                    let mut budget = self.budget;
                    return self.tree(root, &mut Vec::new(), &mut budget);
                }
                MARK => self.stack.push(Item::Mark),
                POP => {
                    self.pop()?;
                }
                POP_MARK => {
                    self.pop_to_mark()?;
                }
                DUP => {
                    let top = self.top_node()?;
                    self.stack.push(Item::Node(top));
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
                EMPTY_LIST => self.push_node(Node::List(Vec::new())),
                LIST => {
                    let items = self.pop_to_mark()?;
                    self.push_node(Node::List(items));
                }
                APPEND => {
                    let v = self.pop_node()?;
                    self.extend_list(vec![v])?;
                }
                APPENDS => {
                    let items = self.pop_to_mark()?;
                    self.extend_list(items)?;
                }
                EMPTY_TUPLE => self.push_node(Node::Tuple(Vec::new())),
                TUPLE1 | TUPLE2 | TUPLE3 => {
                    let n = usize::from(op - TUPLE1 + 1);
                    let mut items = Vec::with_capacity(n);
                    for _ in 0..n {
                        items.push(self.pop_node()?);
                    }
                    items.reverse();
                    self.push_node(Node::Tuple(items));
                }
                TUPLE => {
                    let items = self.pop_to_mark()?;
                    self.push_node(Node::Tuple(items));
                }
                EMPTY_DICT => self.push_node(Node::Dict(Dict::default())),
                DICT => {
                    let items = self.pop_to_mark()?;
                    self.push_node(Node::Dict(Dict::default()));
                    self.set_items(items)?;
                }
                SETITEM => {
                    let v = self.pop_node()?;
                    let k = self.pop_node()?;
                    self.set_items(vec![k, v])?;
                }
                SETITEMS => {
                    let items = self.pop_to_mark()?;
                    self.set_items(items)?;
                }
                GLOBAL => {
                    let module = self.line()?.to_string();
                    let name = self.line()?.to_string();
                    self.push_node(Node::Global(module, name));
                }
                STACK_GLOBAL => {
                    let name = self.pop_node()?;
                    let module = self.pop_node()?;
                    match (self.str_of(module), self.str_of(name)) {
                        (Some(m), Some(n)) => {
                            let global = Node::Global(m.to_string(), n.to_string());
                            self.push_node(global);
                        }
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
                    let entry = *self
                        .memo
                        .get(&key)
                        .ok_or_else(|| self.error(format!("memo {key} missing")))?;
                    self.stack.push(Item::Node(entry));
                }
                // Any other opcode would build or call something this reader does not model
                // (sets, persistent ids, out-of-band buffers, arbitrary objects).
                other => return Err(self.error(format!("unsupported opcode 0x{other:02x}"))),
            }
            if let Some(&Item::Node(top)) = self.stack.last()
                && let Node::Global(module, name) = &self.nodes[top]
            {
                let known = is_known_global(module, name);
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
        nodes: Vec::new(),
        memo: Default::default(),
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
    fn a_shared_object_reads_as_filled_through_every_reference() {
        // Python 3.11: a = [1, 2]; pickle.dumps([a, a], protocol=2). The inner list is
        // memoised (q 1) while still empty and filled afterwards (e); the second reference
        // (h 1) must see the filled list, as Python's memo holds the object, not a copy.
        let bytes = [
            128, 2, 93, 113, 0, 40, 93, 113, 1, 40, 75, 1, 75, 2, 101, 104, 1, 101, 46,
        ];
        let inner = Value::List(vec![Value::Int(1), Value::Int(2)]);
        assert_eq!(
            from_pickle(&bytes).unwrap(),
            Value::List(vec![inner.clone(), inner])
        );
    }

    #[test]
    fn a_container_holding_itself_is_an_error() {
        // Python 3.11: b = []; b.append(b); pickle.dumps(b, protocol=2).
        let bytes = [128, 2, 93, 113, 0, 104, 0, 97, 46];
        let error = from_pickle(&bytes).unwrap_err().to_string();
        assert!(error.contains("holds itself"), "{error}");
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
