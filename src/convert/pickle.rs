//! Reads PyTorch state_dicts without Python: the zip checkpoint format of
//! `torch.save` (torch >= 1.6) and plain safetensors files.
//!
//! A torch zip holds `<archive>/data.pkl` (a pickle of the state_dict whose
//! tensors point at storages through persistent ids) and one raw record per
//! storage, `<archive>/data/<key>`. The pickle is interpreted by a small
//! stack machine that never calls anything: the few callables a state_dict
//! uses (`OrderedDict`, `_rebuild_tensor_v2`, ...) are recognised by name,
//! every other object becomes inert. All input is untrusted: every read is
//! bounds-checked and every size is checked before anything is allocated.

use crate::error::{Error, Result};
use crate::weights::{read_safetensors, Tensor};
use std::collections::{BTreeMap, HashMap};
use std::io::{Cursor, Read};
use std::path::Path;

/// Largest `data.pkl` accepted (a state_dict's pickle is kilobytes).
const MAX_PICKLE_BYTES: u64 = 1 << 30;
/// Largest tensor, in elements, built from one storage.
const MAX_TENSOR_ELEMS: usize = 1 << 31;
/// A view may repeat storage elements (zero or overlapping strides), but not
/// by more than this factor (or `MIN_VIEW_ELEMS`, whichever is larger): it
/// keeps a few bytes of pickle from asking for gigabytes.
const MAX_VIEW_REPEAT: usize = 16;
const MIN_VIEW_ELEMS: usize = 1 << 20;
/// Deflate cannot expand more than about 1032:1.
const MAX_DEFLATE_RATIO: u64 = 1100;
/// Tensors have at most this many dimensions here (torch allows 64).
const MAX_DIMS: usize = 64;

/// Reads a state_dict from a torch zip checkpoint (`.pth`, `.pt`, `.bin`) or a
/// safetensors file, chosen by the file's first bytes, as f32 tensors.
pub fn read_state_dict(path: &Path) -> Result<BTreeMap<String, Tensor>> {
    let bytes = crate::weights::read_file(path)?;
    let is_safetensors = path
        .extension()
        .is_some_and(|e| e.eq_ignore_ascii_case("safetensors"));
    if bytes.starts_with(b"PK") && !is_safetensors {
        read_torch_zip(path, &bytes)
    } else if bytes.starts_with(&[0x80, 0x02, 0x8a, 0x0a]) && !is_safetensors {
        // Pickled magic number 0x1950a86a20f9469cfc6c: the pre-zip format.
        Err(fail(
            path,
            "this is the legacy (pre-1.6) torch.save format, which is not supported; \
             re-save it with torch >= 1.6 (`torch.save(torch.load(f), f)`) or export safetensors",
        ))
    } else if is_safetensors || bytes.get(8) == Some(&b'{') {
        read_safetensors_state_dict(path, &bytes)
    } else {
        Err(fail(
            path,
            "neither a torch zip checkpoint nor a safetensors file (unrecognised first bytes; truncated?)",
        ))
    }
}

/// Reads a safetensors state_dict held in memory (`path` names it in errors).
pub fn read_safetensors_state_dict(path: &Path, bytes: &[u8]) -> Result<BTreeMap<String, Tensor>> {
    let (tensors, _) = read_safetensors(path, bytes)?;
    Ok(tensors.into_iter().collect())
}

/// Reads a torch zip checkpoint held in memory (`path` names it in errors).
pub fn read_torch_zip(path: &Path, bytes: &[u8]) -> Result<BTreeMap<String, Tensor>> {
    read_zip_inner(bytes).map_err(|reason| fail(path, reason))
}

/// Reads the state_dict stored under `key` of a torch zip checkpoint whose
/// top level is a dict of several entries (e.g. a training checkpoint's
/// `{'step', 'model', 'ema'}`); other entries are never loaded.
pub fn read_torch_zip_entry(
    path: &Path,
    bytes: &[u8],
    key: &str,
) -> Result<BTreeMap<String, Tensor>> {
    read_zip_with(bytes, Some(key)).map_err(|reason| fail(path, reason))
}

fn fail(path: &Path, reason: impl Into<String>) -> Error {
    Error::Checkpoint {
        path: path.to_path_buf(),
        reason: reason.into(),
    }
}

type Archive<'a> = zip::ZipArchive<Cursor<&'a [u8]>>;

fn read_zip_inner(bytes: &[u8]) -> std::result::Result<BTreeMap<String, Tensor>, String> {
    read_zip_with(bytes, None)
}

fn read_zip_with(
    bytes: &[u8],
    entry: Option<&str>,
) -> std::result::Result<BTreeMap<String, Tensor>, String> {
    let mut zip = zip::ZipArchive::new(Cursor::new(bytes))
        .map_err(|e| format!("not a readable zip archive (truncated or corrupt?): {e}"))?;
    let prefix = find_prefix(&zip)?;
    let pkl_name = format!("{prefix}data.pkl");
    let pkl = read_entry(&mut zip, &pkl_name, None, bytes.len())?;
    let big_endian =
        match read_optional_entry(&mut zip, &format!("{prefix}byteorder"), bytes.len())? {
            None => false,
            Some(b) => match b.as_slice() {
                b"little" => false,
                b"big" => true,
                other => {
                    return Err(format!(
                        "`{prefix}byteorder` is {:?}; expected \"little\" or \"big\"",
                        String::from_utf8_lossy(other)
                    ))
                }
            },
        };
    let mut machine = Machine::new(&pkl);
    let mut top = machine.run().map_err(|e| format!("`{pkl_name}`: {e}"))?;
    if let Some(key) = entry {
        top = machine.entry(top, key)?;
    }
    let mut loader = StorageLoader {
        zip: &mut zip,
        prefix: &prefix,
        archive_len: bytes.len(),
        big_endian,
        cache: HashMap::new(),
    };
    machine.state_dict(top, &mut loader)
}

/// The folder holding `data.pkl` (torch names it after the file; it varies).
fn find_prefix(zip: &Archive<'_>) -> std::result::Result<String, String> {
    let mut found: Vec<&str> = zip
        .file_names()
        .filter(|n| *n == "data.pkl" || n.ends_with("/data.pkl"))
        .collect();
    found.sort_by_key(|n| (n.matches('/').count(), n.len()));
    match found.as_slice() {
        [] => Err("no `data.pkl` in the zip archive: not a torch.save checkpoint".into()),
        [one] => Ok(one.trim_end_matches("data.pkl").to_string()),
        [a, b, ..] if a.matches('/').count() < b.matches('/').count() => {
            Ok(a.trim_end_matches("data.pkl").to_string())
        }
        many => Err(format!(
            "the zip archive holds several pickles ({}); expected one `<folder>/data.pkl`",
            many.join(", ")
        )),
    }
}

fn read_optional_entry(
    zip: &mut Archive<'_>,
    name: &str,
    archive_len: usize,
) -> std::result::Result<Option<Vec<u8>>, String> {
    if zip.index_for_name(name).is_none() {
        return Ok(None);
    }
    read_entry(zip, name, None, archive_len).map(Some)
}

/// Reads one entry completely; `expected` is the exact size it must have.
fn read_entry(
    zip: &mut Archive<'_>,
    name: &str,
    expected: Option<u64>,
    archive_len: usize,
) -> std::result::Result<Vec<u8>, String> {
    let mut file = match zip.by_name(name) {
        Ok(f) => f,
        Err(zip::result::ZipError::FileNotFound) => {
            return Err(format!("`{name}` is missing from the zip archive"))
        }
        Err(e) => return Err(format!("cannot open `{name}` in the zip archive: {e}")),
    };
    let declared = file.size();
    if let Some(want) = expected {
        if declared != want {
            return Err(format!(
                "`{name}` holds {declared} bytes; the pickle says it should hold {want}"
            ));
        }
    }
    let limit = match file.compression() {
        zip::CompressionMethod::Stored => archive_len as u64,
        _ => (archive_len as u64).saturating_mul(MAX_DEFLATE_RATIO),
    }
    .min(if name.ends_with("data.pkl") {
        MAX_PICKLE_BYTES
    } else {
        u64::MAX
    });
    if declared > limit {
        return Err(format!(
            "`{name}` claims {declared} bytes, more than the archive can hold"
        ));
    }
    let mut buf = Vec::with_capacity(declared.min(archive_len as u64) as usize);
    (&mut file)
        .take(declared.saturating_add(1))
        .read_to_end(&mut buf)
        .map_err(|e| {
            format!("cannot read `{name}` from the zip archive (truncated or corrupt?): {e}")
        })?;
    if buf.len() as u64 != declared {
        return Err(format!(
            "`{name}` has {} bytes; its zip header says {declared}",
            buf.len()
        ));
    }
    Ok(buf)
}

#[derive(Clone, Copy, Debug, PartialEq)]
enum DType {
    F32,
    F16,
    BF16,
    F64,
}

impl DType {
    fn size(self) -> usize {
        match self {
            DType::F32 => 4,
            DType::F16 | DType::BF16 => 2,
            DType::F64 => 8,
        }
    }
}

/// Storage types of `torch.save`'s persistent ids (`torch.FloatStorage`, ...).
fn storage_dtype(module: &str, name: &str) -> std::result::Result<DType, String> {
    match (module, name) {
        ("torch", "FloatStorage") => Ok(DType::F32),
        ("torch", "HalfStorage") => Ok(DType::F16),
        ("torch", "BFloat16Storage") => Ok(DType::BF16),
        ("torch", "DoubleStorage") => Ok(DType::F64),
        _ => Err(format!(
            "storage type {module}.{name} is not supported (expected a floating-point storage: \
             torch.FloatStorage, HalfStorage, BFloat16Storage or DoubleStorage)"
        )),
    }
}

/// One value on the pickle stack. Containers live in an arena and are
/// referred to by index, so memo references share (and see mutations of)
/// the same object, cycles are harmless, and dropping never recurses.
#[derive(Clone, Copy, Debug)]
enum V {
    None,
    Bool(bool),
    Int(i64),
    Float(f64),
    Obj(usize),
}

#[derive(Debug)]
enum Obj {
    Str(String),
    Bytes,
    /// An integer wider than 64 bits; only its existence matters.
    BigInt,
    Tuple(Vec<V>),
    List(Vec<V>),
    /// Python dicts and `OrderedDict`s; insertion order kept, later keys win.
    Dict(Vec<(V, V)>),
    Global {
        module: String,
        name: String,
    },
    Storage(StorageRef),
    Tensor(TensorRef),
    /// What an unknown callable or class returned: never looked into.
    Opaque(String),
}

#[derive(Clone, Debug)]
struct StorageRef {
    /// Err: an unsupported storage type, reported if a tensor uses it.
    dtype: std::result::Result<DType, String>,
    key: String,
    numel: usize,
}

#[derive(Clone, Debug)]
struct TensorRef {
    storage: StorageRef,
    offset: usize,
    size: Vec<usize>,
    stride: Vec<usize>,
}

struct Machine<'a> {
    data: &'a [u8],
    pos: usize,
    /// Where the opcode being run started (for errors).
    op_pos: usize,
    stack: Vec<V>,
    metastack: Vec<Vec<V>>,
    memo: HashMap<u64, V>,
    objs: Vec<Obj>,
}

type R<T> = std::result::Result<T, String>;

impl<'a> Machine<'a> {
    fn new(data: &'a [u8]) -> Self {
        Machine {
            data,
            pos: 0,
            op_pos: 0,
            stack: Vec::new(),
            metastack: Vec::new(),
            memo: HashMap::new(),
            objs: Vec::new(),
        }
    }

    fn err<T>(&self, what: impl std::fmt::Display) -> R<T> {
        Err(format!("{what} (opcode at byte {})", self.op_pos))
    }

    fn take(&mut self, n: usize) -> R<&'a [u8]> {
        let end = self.pos.checked_add(n).filter(|&e| e <= self.data.len());
        match end {
            Some(end) => {
                let s = &self.data[self.pos..end];
                self.pos = end;
                Ok(s)
            }
            None => self.err(format!(
                "the pickle ends early: {n} bytes needed at byte {}, {} left",
                self.pos,
                self.data.len().saturating_sub(self.pos)
            )),
        }
    }

    fn array<const N: usize>(&mut self) -> R<[u8; N]> {
        let s = self.take(N)?;
        let mut a = [0u8; N];
        a.copy_from_slice(s);
        Ok(a)
    }

    fn u8(&mut self) -> R<u8> {
        Ok(self.array::<1>()?[0])
    }

    fn u32(&mut self) -> R<u32> {
        Ok(u32::from_le_bytes(self.array()?))
    }

    fn u64(&mut self) -> R<u64> {
        Ok(u64::from_le_bytes(self.array()?))
    }

    fn len_u64(&mut self, n: u64) -> R<usize> {
        match usize::try_from(n) {
            Ok(n) if n <= self.data.len() => Ok(n),
            _ => self.err(format!("length {n} is longer than the pickle")),
        }
    }

    /// A text argument up to (not including) the next newline.
    fn line(&mut self) -> R<&'a str> {
        let rest = self.data.get(self.pos..).unwrap_or_default();
        let Some(n) = rest.iter().position(|&b| b == b'\n') else {
            return self.err("unterminated text argument");
        };
        let s = self.take(n + 1)?;
        match std::str::from_utf8(&s[..n]) {
            Ok(s) => Ok(s),
            Err(_) => self.err("text argument is not UTF-8"),
        }
    }

    fn text(&mut self, n: usize) -> R<String> {
        let b = self.take(n)?;
        match std::str::from_utf8(b) {
            Ok(s) => Ok(s.to_string()),
            Err(_) => self.err("string is not valid UTF-8"),
        }
    }

    fn alloc(&mut self, o: Obj) -> V {
        self.objs.push(o);
        V::Obj(self.objs.len() - 1)
    }

    fn push(&mut self, v: V) {
        self.stack.push(v);
    }

    fn pop(&mut self) -> R<V> {
        match self.stack.pop() {
            Some(v) => Ok(v),
            None => self.err("stack underflow"),
        }
    }

    fn top(&self) -> R<V> {
        match self.stack.last() {
            Some(&v) => Ok(v),
            None => self.err("stack underflow"),
        }
    }

    /// Everything pushed since the last MARK, which is removed.
    fn pop_mark(&mut self) -> R<Vec<V>> {
        match self.metastack.pop() {
            Some(prev) => Ok(std::mem::replace(&mut self.stack, prev)),
            None => self.err("no MARK on the stack"),
        }
    }

    fn obj(&self, v: V) -> Option<&Obj> {
        match v {
            V::Obj(i) => self.objs.get(i),
            _ => None,
        }
    }

    fn describe(&self, v: V) -> String {
        match v {
            V::None => "None".into(),
            V::Bool(b) => format!("bool {b}"),
            V::Int(i) => format!("int {i}"),
            V::Float(f) => format!("float {f}"),
            V::Obj(_) => match self.obj(v) {
                Some(Obj::Str(s)) if s.chars().count() > 60 => {
                    format!("str {:?}...", s.chars().take(60).collect::<String>())
                }
                Some(Obj::Str(s)) => format!("str {s:?}"),
                Some(Obj::Bytes) => "bytes".into(),
                Some(Obj::BigInt) => "a big int".into(),
                Some(Obj::Tuple(t)) => format!("a {}-tuple", t.len()),
                Some(Obj::List(_)) => "a list".into(),
                Some(Obj::Dict(_)) => "a dict".into(),
                Some(Obj::Global { module, name }) => format!("{module}.{name}"),
                Some(Obj::Storage(_)) => "a storage".into(),
                Some(Obj::Tensor(_)) => "a tensor".into(),
                Some(Obj::Opaque(c)) => format!("a {c} object"),
                None => "a dangling reference".into(),
            },
        }
    }

    fn str_of(&self, v: V) -> Option<&str> {
        match self.obj(v) {
            Some(Obj::Str(s)) => Some(s),
            _ => None,
        }
    }

    fn tuple_of(&self, v: V) -> Option<&[V]> {
        match self.obj(v) {
            Some(Obj::Tuple(t)) => Some(t),
            _ => None,
        }
    }

    fn memo_put(&mut self, key: u64) -> R<()> {
        let v = self.top()?;
        self.memo.insert(key, v);
        Ok(())
    }

    fn memo_get(&mut self, key: u64) -> R<()> {
        match self.memo.get(&key) {
            Some(&v) => {
                self.push(v);
                Ok(())
            }
            None => self.err(format!("memo key {key} was never stored")),
        }
    }

    fn set_items(&mut self, dict: V, items: &[V]) -> R<()> {
        if !items.len().is_multiple_of(2) {
            return self.err("SETITEMS with an odd number of items");
        }
        let what = self.describe(dict);
        match dict {
            V::Obj(i) => match self.objs.get_mut(i) {
                Some(Obj::Dict(d)) => {
                    d.extend(items.chunks_exact(2).map(|kv| (kv[0], kv[1])));
                    Ok(())
                }
                // Setting items on an inert object: ignored like its state.
                Some(Obj::Opaque(_)) => Ok(()),
                _ => self.err(format!("SETITEM(S) on {what}, not a dict")),
            },
            _ => self.err(format!("SETITEM(S) on {what}, not a dict")),
        }
    }

    fn append(&mut self, list: V, items: &[V]) -> R<()> {
        let what = self.describe(list);
        match list {
            V::Obj(i) => match self.objs.get_mut(i) {
                Some(Obj::List(l)) => {
                    l.extend_from_slice(items);
                    Ok(())
                }
                Some(Obj::Opaque(_)) => Ok(()),
                _ => self.err(format!("APPEND(S) on {what}, not a list")),
            },
            _ => self.err(format!("APPEND(S) on {what}, not a list")),
        }
    }

    fn int_from_le(&mut self, b: &[u8]) -> V {
        if b.is_empty() {
            return V::Int(0);
        }
        if b.len() > 8 {
            // Wider than i64 unless it is a sign extension of a smaller value.
            let (lo, hi) = b.split_at(8);
            let neg = lo[7] & 0x80 != 0;
            let ext = if neg { 0xff } else { 0 };
            if hi.iter().any(|&x| x != ext) {
                return self.alloc(Obj::BigInt);
            }
            return self.int_from_le(lo);
        }
        let neg = b[b.len() - 1] & 0x80 != 0;
        let mut a = [if neg { 0xff } else { 0 }; 8];
        a[..b.len()].copy_from_slice(b);
        V::Int(i64::from_le_bytes(a))
    }

    /// Runs the pickle to its STOP and returns the value it built.
    fn run(&mut self) -> R<V> {
        loop {
            self.op_pos = self.pos;
            let op = match self.data.get(self.pos) {
                Some(&op) => op,
                None => return self.err("the pickle ends without STOP"),
            };
            self.pos += 1;
            match op {
                0x80 => {
                    // PROTO
                    let p = self.u8()?;
                    if p > 5 {
                        return self.err(format!("pickle protocol {p} is not supported"));
                    }
                }
                0x95 => {
                    // FRAME: a length hint only.
                    self.u64()?;
                }
                b'.' => return self.pop(), // STOP
                b'(' => {
                    // MARK
                    let cur = std::mem::take(&mut self.stack);
                    self.metastack.push(cur);
                }
                b'0' => {
                    self.pop()?; // POP
                }
                b'1' => {
                    self.pop_mark()?; // POP_MARK
                }
                b'2' => {
                    let v = self.top()?; // DUP
                    self.push(v);
                }
                b'N' => self.push(V::None),
                0x88 => self.push(V::Bool(true)),
                0x89 => self.push(V::Bool(false)),
                b'J' => {
                    let v = i32::from_le_bytes(self.array()?);
                    self.push(V::Int(v as i64));
                }
                b'K' => {
                    let v = self.u8()?;
                    self.push(V::Int(v as i64));
                }
                b'M' => {
                    let v = u16::from_le_bytes(self.array()?);
                    self.push(V::Int(v as i64));
                }
                b'I' => {
                    // INT (protocol 0), also spelling True/False as 01/00.
                    let s = self.line()?;
                    let v = match s {
                        "01" => V::Bool(true),
                        "00" => V::Bool(false),
                        _ => match s.trim().parse::<i64>() {
                            Ok(i) => V::Int(i),
                            Err(_) => return self.err(format!("bad INT argument {s:?}")),
                        },
                    };
                    self.push(v);
                }
                0x8a => {
                    // LONG1
                    let n = self.u8()? as usize;
                    let b = self.take(n)?;
                    let v = self.int_from_le(b);
                    self.push(v);
                }
                0x8b => {
                    // LONG4
                    let n = self.u32()?;
                    if n > i32::MAX as u32 {
                        return self.err("negative LONG4 length");
                    }
                    let n = self.len_u64(n as u64)?;
                    let b = self.take(n)?;
                    let v = self.int_from_le(b);
                    self.push(v);
                }
                b'G' => {
                    let v = f64::from_be_bytes(self.array()?);
                    self.push(V::Float(v));
                }
                b'X' => {
                    let n = self.u32()? as u64;
                    let n = self.len_u64(n)?;
                    let s = self.text(n)?;
                    let v = self.alloc(Obj::Str(s));
                    self.push(v);
                }
                0x8c => {
                    let n = self.u8()? as usize;
                    let s = self.text(n)?;
                    let v = self.alloc(Obj::Str(s));
                    self.push(v);
                }
                0x8d => {
                    let n = self.u64()?;
                    let n = self.len_u64(n)?;
                    let s = self.text(n)?;
                    let v = self.alloc(Obj::Str(s));
                    self.push(v);
                }
                b'T' | b'U' => {
                    // BINSTRING / SHORT_BINSTRING (Python 2 str): kept as text.
                    let n = if op == b'T' {
                        let n = i32::from_le_bytes(self.array()?);
                        if n < 0 {
                            return self.err("negative BINSTRING length");
                        }
                        self.len_u64(n as u64)?
                    } else {
                        self.u8()? as usize
                    };
                    let b = self.take(n)?;
                    let s = b.iter().map(|&c| c as char).collect();
                    let v = self.alloc(Obj::Str(s));
                    self.push(v);
                }
                b'B' | b'C' | 0x8e => {
                    // BINBYTES, SHORT_BINBYTES, BINBYTES8
                    let n = match op {
                        b'B' => self.u32()? as u64,
                        b'C' => self.u8()? as u64,
                        _ => self.u64()?,
                    };
                    let n = self.len_u64(n)?;
                    self.take(n)?;
                    let v = self.alloc(Obj::Bytes);
                    self.push(v);
                }
                b'}' => {
                    let v = self.alloc(Obj::Dict(Vec::new()));
                    self.push(v);
                }
                b']' => {
                    let v = self.alloc(Obj::List(Vec::new()));
                    self.push(v);
                }
                b')' => {
                    let v = self.alloc(Obj::Tuple(Vec::new()));
                    self.push(v);
                }
                b't' => {
                    let items = self.pop_mark()?;
                    let v = self.alloc(Obj::Tuple(items));
                    self.push(v);
                }
                0x85..=0x87 => {
                    // TUPLE1..TUPLE3
                    let n = (op - 0x84) as usize;
                    if self.stack.len() < n {
                        return self.err("stack underflow");
                    }
                    let items = self.stack.split_off(self.stack.len() - n);
                    let v = self.alloc(Obj::Tuple(items));
                    self.push(v);
                }
                b'l' => {
                    let items = self.pop_mark()?;
                    let v = self.alloc(Obj::List(items));
                    self.push(v);
                }
                b'd' => {
                    let items = self.pop_mark()?;
                    let v = self.alloc(Obj::Dict(Vec::new()));
                    self.set_items(v, &items)?;
                    self.push(v);
                }
                b's' => {
                    let value = self.pop()?;
                    let key = self.pop()?;
                    let dict = self.top()?;
                    self.set_items(dict, &[key, value])?;
                }
                b'u' => {
                    let items = self.pop_mark()?;
                    let dict = self.top()?;
                    self.set_items(dict, &items)?;
                }
                b'a' => {
                    let value = self.pop()?;
                    let list = self.top()?;
                    self.append(list, &[value])?;
                }
                b'e' => {
                    let items = self.pop_mark()?;
                    let list = self.top()?;
                    self.append(list, &items)?;
                }
                b'q' => {
                    let k = self.u8()? as u64;
                    self.memo_put(k)?;
                }
                b'r' => {
                    let k = self.u32()? as u64;
                    self.memo_put(k)?;
                }
                0x94 => {
                    // MEMOIZE
                    let k = self.memo.len() as u64;
                    self.memo_put(k)?;
                }
                b'p' => {
                    let s = self.line()?;
                    match s.parse::<u64>() {
                        Ok(k) => self.memo_put(k)?,
                        Err(_) => return self.err(format!("bad PUT argument {s:?}")),
                    }
                }
                b'h' => {
                    let k = self.u8()? as u64;
                    self.memo_get(k)?;
                }
                b'j' => {
                    let k = self.u32()? as u64;
                    self.memo_get(k)?;
                }
                b'g' => {
                    let s = self.line()?;
                    match s.parse::<u64>() {
                        Ok(k) => self.memo_get(k)?,
                        Err(_) => return self.err(format!("bad GET argument {s:?}")),
                    }
                }
                b'c' => {
                    let module = self.line()?.to_string();
                    let name = self.line()?.to_string();
                    let v = self.alloc(Obj::Global { module, name });
                    self.push(v);
                }
                0x93 => {
                    // STACK_GLOBAL
                    let name = self.pop()?;
                    let module = self.pop()?;
                    let (Some(m), Some(n)) = (self.str_of(module), self.str_of(name)) else {
                        return self.err("STACK_GLOBAL needs two strings");
                    };
                    let g = Obj::Global {
                        module: m.to_string(),
                        name: n.to_string(),
                    };
                    let v = self.alloc(g);
                    self.push(v);
                }
                b'R' => {
                    let args = self.pop()?;
                    let func = self.pop()?;
                    let v = self.call(func, args)?;
                    self.push(v);
                }
                0x81 => {
                    // NEWOBJ: cls.__new__(cls, *args); never needed for tensors.
                    let _args = self.pop()?;
                    let cls = self.pop()?;
                    let v = self.opaque(cls);
                    self.push(v);
                }
                0x92 => {
                    // NEWOBJ_EX
                    let _kwargs = self.pop()?;
                    let _args = self.pop()?;
                    let cls = self.pop()?;
                    let v = self.opaque(cls);
                    self.push(v);
                }
                b'b' => {
                    // BUILD: object state (e.g. a state_dict's `_metadata`);
                    // nothing we read depends on it.
                    let _state = self.pop()?;
                    self.top()?;
                }
                b'Q' => {
                    let pid = self.pop()?;
                    let v = self.persistent_load(pid)?;
                    self.push(v);
                }
                b'P' => return self.err("text persistent ids (PERSID) are not used by torch.save"),
                _ => return self.err(format!("unknown or unsupported pickle opcode 0x{op:02x}")),
            }
        }
    }

    fn opaque(&mut self, cls: V) -> V {
        let name = self.describe(cls);
        self.alloc(Obj::Opaque(name))
    }

    /// REDUCE: only the callables a state_dict needs do anything.
    fn call(&mut self, func: V, args: V) -> R<V> {
        let (module, name) = match self.obj(func) {
            Some(Obj::Global { module, name }) => (module.clone(), name.clone()),
            _ => {
                return self.err(format!(
                    "REDUCE calls {}, not a global",
                    self.describe(func)
                ))
            }
        };
        let Some(a) = self.tuple_of(args).map(|a| a.to_vec()) else {
            return self.err(format!(
                "REDUCE arguments for {module}.{name} are not a tuple"
            ));
        };
        match (module.as_str(), name.as_str()) {
            ("collections", "OrderedDict") | ("builtins", "dict") | ("__builtin__", "dict") => {
                let mut items = Vec::new();
                if let Some(&src) = a.first() {
                    let pairs = match self.obj(src) {
                        Some(Obj::List(l)) | Some(Obj::Tuple(l)) => l.clone(),
                        _ => {
                            return self
                                .err(format!("{module}.{name} built from {}", self.describe(src)))
                        }
                    };
                    for p in pairs {
                        match self.tuple_of(p) {
                            Some(&[k, v]) => items.extend([k, v]),
                            _ => return self.err(format!("{module}.{name} item is not a pair")),
                        }
                    }
                }
                let d = self.alloc(Obj::Dict(Vec::new()));
                self.set_items(d, &items)?;
                Ok(d)
            }
            ("torch._utils", "_rebuild_tensor_v2") | ("torch._utils", "_rebuild_tensor") => {
                self.rebuild_tensor(&a)
            }
            ("torch._utils", "_rebuild_parameter")
            | ("torch._utils", "_rebuild_parameter_with_state") => match a.first() {
                Some(&t) if matches!(self.obj(t), Some(Obj::Tensor(_))) => Ok(t),
                _ => self.err("_rebuild_parameter without a tensor"),
            },
            ("torch._tensor", "_rebuild_from_type_v2") => {
                // (func, type, args, state): a Tensor subclass; rebuild the tensor itself.
                let (Some(&f), Some(&inner)) = (a.first(), a.get(2)) else {
                    return self.err("_rebuild_from_type_v2 needs (func, type, args, state)");
                };
                if matches!(self.obj(f), Some(Obj::Global { name, .. }) if name == "_rebuild_from_type_v2")
                {
                    return self.err("_rebuild_from_type_v2 calls itself");
                }
                self.call(f, inner)
            }
            _ => Ok(self.alloc(Obj::Opaque(format!("{module}.{name}")))),
        }
    }

    fn usize_arg(&self, v: V, what: &str) -> R<usize> {
        match v {
            V::Int(i) if i >= 0 => {
                usize::try_from(i).or_else(|_| self.err(format!("{what} {i} is too large")))
            }
            _ => self.err(format!(
                "tensor {what} is {}, expected a non-negative int",
                self.describe(v)
            )),
        }
    }

    fn dims_arg(&self, v: V, what: &str) -> R<Vec<usize>> {
        let Some(t) = self.tuple_of(v) else {
            return self.err(format!(
                "tensor {what} is {}, expected a tuple",
                self.describe(v)
            ));
        };
        if t.len() > MAX_DIMS {
            return self.err(format!("tensor {what} has {} dimensions", t.len()));
        }
        t.iter().map(|&x| self.usize_arg(x, what)).collect()
    }

    /// `_rebuild_tensor_v2(storage, offset, size, stride, requires_grad, hooks, ...)`.
    fn rebuild_tensor(&mut self, a: &[V]) -> R<V> {
        let [st, off, size, stride, ..] = a else {
            return self.err("_rebuild_tensor_v2 needs (storage, offset, size, stride, ...)");
        };
        let storage = match self.obj(*st) {
            Some(Obj::Storage(s)) => s.clone(),
            _ => {
                return self.err(format!(
                    "tensor storage is {}, not a storage",
                    self.describe(*st)
                ))
            }
        };
        let offset = self.usize_arg(*off, "storage offset")?;
        let size = self.dims_arg(*size, "size")?;
        let stride = self.dims_arg(*stride, "stride")?;
        if size.len() != stride.len() {
            return self.err(format!(
                "tensor size {size:?} and stride {stride:?} differ in length"
            ));
        }
        Ok(self.alloc(Obj::Tensor(TensorRef {
            storage,
            offset,
            size,
            stride,
        })))
    }

    /// `('storage', storage_type, key, location, numel)`.
    fn persistent_load(&mut self, pid: V) -> R<V> {
        let Some(t) = self.tuple_of(pid) else {
            return self.err(format!(
                "persistent id is {}, not a tuple",
                self.describe(pid)
            ));
        };
        let [tag, ty, key, _location, numel] = t else {
            return self.err(format!(
                "persistent id has {} fields; expected 5 ('storage', type, key, location, numel)",
                t.len()
            ));
        };
        if self.str_of(*tag) != Some("storage") {
            return self.err(format!(
                "persistent id tag is {}, expected 'storage'",
                self.describe(*tag)
            ));
        }
        let dtype = match self.obj(*ty) {
            Some(Obj::Global { module, name }) => storage_dtype(module, name),
            _ => {
                return self.err(format!(
                    "storage type is {}, not a global",
                    self.describe(*ty)
                ))
            }
        };
        let key = match self.obj(*key) {
            Some(Obj::Str(s)) => s.clone(),
            _ => {
                return self.err(format!(
                    "storage key is {}, not a string",
                    self.describe(*key)
                ))
            }
        };
        if key.is_empty()
            || key.len() > 64
            || !key
                .chars()
                .all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '.')
            || key.contains("..")
        {
            return self.err(format!("bad storage key {key:?}"));
        }
        let numel = self.usize_arg(*numel, "storage numel")?;
        Ok(self.alloc(Obj::Storage(StorageRef { dtype, key, numel })))
    }

    /// The value under string key `key` of the dict `top`.
    fn entry(&self, top: V, key: &str) -> R<V> {
        let Some(Obj::Dict(items)) = self.obj(top) else {
            return Err(format!(
                "the pickle holds {}, not a dict with a `{key}` entry",
                self.describe(top)
            ));
        };
        // Later keys win, as in a Python dict.
        let found = items
            .iter()
            .rev()
            .find(|(k, _)| self.str_of(*k) == Some(key))
            .map(|&(_, v)| v);
        found.ok_or_else(|| {
            let keys: Vec<&str> = items.iter().filter_map(|(k, _)| self.str_of(*k)).collect();
            format!(
                "the checkpoint has no `{key}` entry (its keys: {})",
                keys.join(", ")
            )
        })
    }

    /// Turns the unpickled top-level dict into named f32 tensors.
    fn state_dict(
        &self,
        top: V,
        loader: &mut StorageLoader<'_, '_>,
    ) -> R<BTreeMap<String, Tensor>> {
        let items = match self.obj(top) {
            Some(Obj::Dict(d)) => d,
            _ => {
                return Err(format!(
                    "the pickle holds {}, not a state_dict (a dict of tensors)",
                    self.describe(top)
                ))
            }
        };
        let mut out = BTreeMap::new();
        for &(k, v) in items {
            let Some(name) = self.str_of(k) else {
                return Err(format!(
                    "state_dict key {} is not a string",
                    self.describe(k)
                ));
            };
            let t = match self.obj(v) {
                Some(Obj::Tensor(t)) => t,
                _ => {
                    let hint = if matches!(self.obj(v), Some(Obj::Dict(_))) {
                        " (is this a full training checkpoint? save `model.state_dict()` instead)"
                    } else {
                        ""
                    };
                    return Err(format!(
                        "state_dict entry `{name}` is {}, not a tensor{hint}",
                        self.describe(v)
                    ));
                }
            };
            let tensor = loader
                .tensor(t)
                .map_err(|e| format!("tensor `{name}`: {e}"))?;
            out.insert(name.to_string(), tensor);
        }
        Ok(out)
    }
}

struct StorageLoader<'z, 'a> {
    zip: &'z mut Archive<'a>,
    prefix: &'z str,
    archive_len: usize,
    big_endian: bool,
    /// Storages already decoded: key → (dtype, numel, values).
    cache: HashMap<String, (DType, usize, Vec<f32>)>,
}

impl StorageLoader<'_, '_> {
    fn tensor(&mut self, t: &TensorRef) -> R<Tensor> {
        let dtype = t.storage.dtype.clone()?;
        let key = &t.storage.key;
        if !self.cache.contains_key(key) {
            let bytes = t
                .storage
                .numel
                .checked_mul(dtype.size())
                .ok_or_else(|| format!("storage `{key}` size overflows"))?;
            let name = format!("{}data/{key}", self.prefix);
            let raw = read_entry(self.zip, &name, Some(bytes as u64), self.archive_len)?;
            let values = decode(&raw, dtype, self.big_endian);
            self.cache
                .insert(key.clone(), (dtype, t.storage.numel, values));
        }
        let Some((cdt, cnumel, values)) = self.cache.get(key) else {
            return Err(format!("storage `{key}` could not be cached"));
        };
        if *cdt != dtype || *cnumel != t.storage.numel {
            return Err(format!(
                "storage `{key}` is used as {dtype:?}×{} here but as {cdt:?}×{cnumel} elsewhere",
                t.storage.numel
            ));
        }
        let data = gather(values, t.offset, &t.size, &t.stride)?;
        Ok(Tensor {
            shape: t.size.clone(),
            data,
        })
    }
}

fn decode(raw: &[u8], dtype: DType, big_endian: bool) -> Vec<f32> {
    fn word<const N: usize>(c: &[u8], be: bool) -> [u8; N] {
        let mut a = [0u8; N];
        a.copy_from_slice(c);
        if be {
            a.reverse();
        }
        a
    }
    let n = dtype.size();
    let chunks = raw.chunks_exact(n);
    match dtype {
        DType::F32 => chunks
            .map(|c| f32::from_le_bytes(word(c, big_endian)))
            .collect(),
        DType::F64 => chunks
            .map(|c| f64::from_le_bytes(word(c, big_endian)) as f32)
            .collect(),
        DType::F16 => chunks
            .map(|c| f16_to_f32(u16::from_le_bytes(word(c, big_endian))))
            .collect(),
        DType::BF16 => chunks
            .map(|c| f32::from_bits((u16::from_le_bytes(word(c, big_endian)) as u32) << 16))
            .collect(),
    }
}

/// IEEE half to single (exact).
fn f16_to_f32(h: u16) -> f32 {
    let sign = ((h >> 15) as u32) << 31;
    let exp = ((h >> 10) & 0x1f) as u32;
    let frac = (h & 0x3ff) as u32;
    let bits = match exp {
        0 => {
            // Zero or subnormal: frac * 2^-24 is exact in f32.
            let v = frac as f32 * f32::from_bits(0x3380_0000);
            return f32::from_bits(v.to_bits() | sign);
        }
        0x1f => sign | 0x7f80_0000 | (frac << 13),
        e => sign | ((e + 112) << 23) | (frac << 13),
    };
    f32::from_bits(bits)
}

/// Copies the strided view `(offset, size, stride)` of `storage` into a
/// row-major buffer, after checking every index it will touch is in range.
fn gather(storage: &[f32], offset: usize, size: &[usize], stride: &[usize]) -> R<Vec<f32>> {
    let numel = size
        .iter()
        .try_fold(1usize, |a, &s| a.checked_mul(s))
        .ok_or_else(|| format!("size {size:?} overflows"))?;
    if offset > storage.len() {
        return Err(format!(
            "storage offset {offset} is past the storage's {} elements",
            storage.len()
        ));
    }
    if numel == 0 {
        return Ok(Vec::new());
    }
    let mut last = offset;
    for (&s, &st) in size.iter().zip(stride) {
        last = (s - 1)
            .checked_mul(st)
            .and_then(|x| last.checked_add(x))
            .ok_or_else(|| format!("size {size:?} with stride {stride:?} overflows"))?;
    }
    if last >= storage.len() {
        return Err(format!(
            "size {size:?}, stride {stride:?} and offset {offset} reach element {last}, \
             but the storage has {} elements",
            storage.len()
        ));
    }
    if numel > MAX_TENSOR_ELEMS
        || numel > (storage.len().saturating_mul(MAX_VIEW_REPEAT)).max(MIN_VIEW_ELEMS)
    {
        return Err(format!(
            "size {size:?} has {numel} elements, far more than its storage's {}",
            storage.len()
        ));
    }
    // Contiguous (size-1 dimensions may carry any stride): one copy.
    let mut want = 1usize;
    let mut contiguous = true;
    for (&s, &st) in size.iter().zip(stride).rev() {
        if s != 1 && st != want {
            contiguous = false;
            break;
        }
        want = want.saturating_mul(s);
    }
    if contiguous {
        return offset
            .checked_add(numel)
            .and_then(|end| storage.get(offset..end))
            .map(<[f32]>::to_vec)
            .ok_or_else(|| "contiguous view out of range".to_string());
    }
    let mut out = Vec::with_capacity(numel);
    let mut idx = vec![0usize; size.len()];
    let mut pos = offset;
    for _ in 0..numel {
        out.push(*storage.get(pos).ok_or("strided view out of range")?);
        // Odometer step, last dimension fastest. Wrapping arithmetic: a
        // size-1 dimension may carry any stride, and the positions actually
        // read were all range-checked above.
        for d in (0..size.len()).rev() {
            idx[d] += 1;
            pos = pos.wrapping_add(stride[d]);
            if idx[d] < size[d] {
                break;
            }
            pos = pos.wrapping_sub(stride[d].wrapping_mul(size[d]));
            idx[d] = 0;
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn gather_transposed_and_offset() {
        let st: Vec<f32> = (0..10).map(|x| x as f32).collect();
        // A 2x3 row-major matrix at offset 1, viewed transposed (3x2).
        let t = gather(&st, 1, &[3, 2], &[1, 3]).unwrap();
        assert_eq!(t, vec![1., 4., 2., 5., 3., 6.]);
        assert_eq!(
            gather(&st, 2, &[2, 2], &[2, 1]).unwrap(),
            vec![2., 3., 4., 5.]
        );
        assert_eq!(gather(&st, 0, &[3], &[0]).unwrap(), vec![0., 0., 0.]);
        assert!(gather(&st, 5, &[2, 3], &[3, 1]).is_err());
        assert!(gather(&st, 11, &[0], &[1]).is_err());
        assert!(gather(&st, 0, &[usize::MAX, 2], &[1, 1]).is_err());
    }

    #[test]
    fn half_precision() {
        assert_eq!(f16_to_f32(0x3c00), 1.0);
        assert_eq!(f16_to_f32(0xc000), -2.0);
        assert_eq!(f16_to_f32(0x0001), 2f32.powi(-24));
        assert_eq!(f16_to_f32(0x8001), -(2f32.powi(-24)));
        assert_eq!(f16_to_f32(0x7bff), 65504.0);
        assert!(f16_to_f32(0x7c00).is_infinite());
        assert!(f16_to_f32(0x7e00).is_nan());
        assert_eq!(f16_to_f32(0x8000).to_bits(), 0x8000_0000);
    }

    #[test]
    fn long_ints() {
        let mut m = Machine::new(&[]);
        assert!(matches!(m.int_from_le(&[0xff]), V::Int(-1)));
        assert!(matches!(m.int_from_le(&[0x00, 0x01]), V::Int(256)));
        assert!(matches!(m.int_from_le(&[0xff; 12]), V::Int(-1)));
        assert!(matches!(
            m.int_from_le(&[1, 0, 0, 0, 0, 0, 0, 0, 1]),
            V::Obj(_)
        ));
    }
}
