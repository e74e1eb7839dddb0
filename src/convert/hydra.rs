//! Hydra run configs (`.hydra/config.yaml`) with OmegaConf `${...}`
//! interpolation resolved.
//!
//! Supported: absolute `${a.b.c}` and relative `${.sibling}` / `${..uncle}`
//! paths (`a[0]` and `a.0` index lists), chains (a value that is itself an
//! interpolation), nested keys (`${a.${b}}`), `\${` escapes. A string that is
//! exactly one interpolation takes the referenced value with its type
//! (number, bool, mapping...); interpolations inside a longer string are
//! formatted into it. Custom resolvers (`${now:%Y}`, `${oc.env:X}`) are not
//! evaluated. The whole tree is resolved when loading, but a node that fails
//! (missing key, cycle, resolver) only makes lookups of that node fail, so an
//! unrelated `${now:...}` does not stop a conversion, as in OmegaConf.

use crate::error::{Error, Result};
use serde_yaml::{Mapping, Value};
use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

/// Deepest chain of interpolations (and `${` nesting) followed; real
/// configs use a handful, and this keeps recursion off the stack limit.
const MAX_DEPTH: usize = 64;
/// Longest string an interpolation may build: doubling `${a}${a}` chains
/// would otherwise grow until memory runs out (a config's values are short).
const MAX_STRING: usize = 1 << 20;
/// Bytes of text all interpolations together may build: one long value
/// referenced from many keys is copied into each.
const MAX_TOTAL: usize = 64 << 20;

/// A loaded and resolved Hydra config.
#[derive(Debug, Clone)]
pub struct HydraConfig {
    path: PathBuf,
    raw: Value,
    resolved: Value,
    /// Dotted path → why that node could not be resolved.
    errors: BTreeMap<String, String>,
}

impl HydraConfig {
    /// Reads and resolves a config file.
    pub fn load(path: &Path) -> Result<Self> {
        let text = crate::weights::read_text(path)?;
        Self::parse(path, &text)
    }

    /// Resolves YAML text (`path` names it in errors).
    pub fn parse(path: &Path, text: &str) -> Result<Self> {
        let fail = |reason: String| Error::Checkpoint {
            path: path.to_path_buf(),
            reason,
        };
        let mut raw: Value =
            serde_yaml::from_str(text).map_err(|e| fail(format!("invalid YAML: {e}")))?;
        raw.apply_merge()
            .map_err(|e| fail(format!("invalid YAML merge key: {e}")))?;
        if !raw.is_mapping() {
            return Err(fail("the config is not a YAML mapping".into()));
        }
        let mut r = Resolver {
            root: &raw,
            cache: HashMap::new(),
            active: Vec::new(),
            built: 0,
        };
        let mut errors = BTreeMap::new();
        let resolved = r.lenient(&mut Vec::new(), &raw, &mut errors);
        Ok(HydraConfig {
            path: path.to_path_buf(),
            raw,
            resolved,
            errors,
        })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The resolved tree (nodes that failed to resolve are null).
    pub fn root(&self) -> &Value {
        &self.resolved
    }

    /// The value as written in the file, before interpolation.
    pub fn raw(&self, key: &str) -> Option<&Value> {
        walk(&self.raw, key)
    }

    /// The resolved value at a dotted path: `Ok(None)` if it is absent, an
    /// error if it (or something inside it) could not be resolved.
    pub fn lookup(&self, key: &str) -> Result<Option<&Value>> {
        for (k, why) in &self.errors {
            let related = k == key
                || k.strip_prefix(key)
                    .is_some_and(|rest| rest.starts_with('.'))
                || key
                    .strip_prefix(k.as_str())
                    .is_some_and(|rest| rest.starts_with('.'));
            if related {
                return Err(self.error(format!("`{k}`: {why}")));
            }
        }
        Ok(walk(&self.resolved, key))
    }

    /// The resolved value at a dotted path, if present and resolvable.
    pub fn get(&self, key: &str) -> Option<&Value> {
        self.lookup(key).ok().flatten()
    }

    pub fn contains(&self, key: &str) -> bool {
        !matches!(self.lookup(key), Ok(None))
    }

    /// The first of `keys` present in the config.
    pub fn first_present<'k>(&self, keys: &[&'k str]) -> Option<&'k str> {
        keys.iter().copied().find(|k| self.contains(k))
    }

    pub fn require(&self, key: &str) -> Result<&Value> {
        self.lookup(key)?
            .ok_or_else(|| self.error(format!("missing config key `{key}`")))
    }

    pub fn usize(&self, key: &str) -> Result<usize> {
        let v = self.require(key)?;
        self.as_usize(key, v)
    }

    pub fn opt_usize(&self, key: &str) -> Result<Option<usize>> {
        self.lookup(key)?.map(|v| self.as_usize(key, v)).transpose()
    }

    pub fn f64(&self, key: &str) -> Result<f64> {
        let v = self.require(key)?;
        self.as_f64(key, v)
    }

    pub fn opt_f64(&self, key: &str) -> Result<Option<f64>> {
        self.lookup(key)?.map(|v| self.as_f64(key, v)).transpose()
    }

    pub fn bool(&self, key: &str) -> Result<bool> {
        let v = self.require(key)?;
        self.as_bool(key, v)
    }

    pub fn opt_bool(&self, key: &str) -> Result<Option<bool>> {
        self.lookup(key)?.map(|v| self.as_bool(key, v)).transpose()
    }

    pub fn str(&self, key: &str) -> Result<&str> {
        let v = self.require(key)?;
        v.as_str()
            .ok_or_else(|| self.error(format!("config `{key}` is {}, expected a string", kind(v))))
    }

    /// A `Checkpoint` error about this config file.
    pub fn error(&self, reason: impl Into<String>) -> Error {
        Error::Checkpoint {
            path: self.path.clone(),
            reason: reason.into(),
        }
    }

    fn as_usize(&self, key: &str, v: &Value) -> Result<usize> {
        v.as_u64()
            .and_then(|n| usize::try_from(n).ok())
            .ok_or_else(|| {
                self.error(format!(
                    "config `{key}` is {}, expected a non-negative integer",
                    kind(v)
                ))
            })
    }

    fn as_f64(&self, key: &str, v: &Value) -> Result<f64> {
        match v {
            Value::Number(n) => n.as_f64(),
            _ => None,
        }
        .ok_or_else(|| self.error(format!("config `{key}` is {}, expected a number", kind(v))))
    }

    fn as_bool(&self, key: &str, v: &Value) -> Result<bool> {
        v.as_bool().ok_or_else(|| {
            self.error(format!(
                "config `{key}` is {}, expected true or false",
                kind(v)
            ))
        })
    }
}

/// A short description of a value for error messages.
pub(crate) fn kind(v: &Value) -> String {
    match v {
        Value::Null => "null".into(),
        Value::Bool(b) => format!("the bool {b}"),
        Value::Number(n) => format!("the number {n}"),
        Value::String(s) if s.chars().count() > 60 => "a long string".into(),
        Value::String(s) => format!("the string {s:?}"),
        Value::Sequence(_) => "a list".into(),
        Value::Mapping(_) => "a mapping".into(),
        Value::Tagged(t) => format!("a value tagged {}", t.tag),
    }
}

/// A mapping key as a path segment.
fn key_text(k: &Value) -> Option<String> {
    match k {
        Value::String(s) => Some(s.clone()),
        Value::Number(n) => Some(n.to_string()),
        Value::Bool(b) => Some(b.to_string()),
        _ => None,
    }
}

fn child<'v>(node: &'v Value, seg: &str) -> Option<&'v Value> {
    match node {
        Value::Mapping(m) => m
            .iter()
            .find(|(k, _)| key_text(k).as_deref() == Some(seg))
            .map(|(_, v)| v),
        Value::Sequence(s) => seg.parse::<usize>().ok().and_then(|i| s.get(i)),
        Value::Tagged(t) => child(&t.value, seg),
        _ => None,
    }
}

fn walk<'v>(root: &'v Value, key: &str) -> Option<&'v Value> {
    if key.is_empty() {
        return Some(root);
    }
    key.split('.').try_fold(root, child)
}

fn dotted(path: &[String]) -> String {
    if path.is_empty() {
        "<root>".into()
    } else {
        path.join(".")
    }
}

#[derive(Debug, Clone, PartialEq)]
enum Piece {
    Text(String),
    /// `${...}`; its key may itself contain interpolations.
    Interp(Vec<Piece>),
}

fn has_interp(s: &str) -> bool {
    s.contains("${")
}

/// Splits a string into text and `${...}` pieces.
fn parse_pieces(s: &str) -> std::result::Result<Vec<Piece>, String> {
    let chars: Vec<char> = s.chars().collect();
    let mut i = 0;
    parse_until(&chars, &mut i, 0)
}

/// `depth` 0 is the top level; inside `${...}` it stops at the closing `}`.
fn parse_until(c: &[char], i: &mut usize, depth: usize) -> std::result::Result<Vec<Piece>, String> {
    if depth > MAX_DEPTH {
        return Err(format!("`${{` nested more than {MAX_DEPTH} deep"));
    }
    let inside = depth > 0;
    let mut out = Vec::new();
    let mut text = String::new();
    while *i < c.len() {
        let at = |k: usize| c.get(*i + k).copied();
        if at(0) == Some('\\') && at(1) == Some('$') && at(2) == Some('{') {
            text.push_str("${");
            *i += 3;
        } else if at(0) == Some('$') && at(1) == Some('{') {
            *i += 2;
            if !text.is_empty() {
                out.push(Piece::Text(std::mem::take(&mut text)));
            }
            let inner = parse_until(c, i, depth + 1)?;
            out.push(Piece::Interp(inner));
        } else if inside && at(0) == Some('}') {
            *i += 1;
            if !text.is_empty() {
                out.push(Piece::Text(text));
            }
            return Ok(out);
        } else {
            text.extend(at(0));
            *i += 1;
        }
    }
    if inside {
        return Err("unterminated `${` (no closing `}`)".into());
    }
    if !text.is_empty() {
        out.push(Piece::Text(text));
    }
    Ok(out)
}

fn render(pieces: &[Piece]) -> String {
    pieces
        .iter()
        .map(|p| match p {
            Piece::Text(t) => t.clone(),
            Piece::Interp(inner) => format!("${{{}}}", render(inner)),
        })
        .collect()
}

/// Formats a scalar the way OmegaConf puts it into a string (Python `str`).
fn scalar_text(v: &Value) -> Option<String> {
    match v {
        Value::String(s) => Some(s.clone()),
        Value::Number(n) => Some(n.to_string()),
        Value::Bool(true) => Some("True".into()),
        Value::Bool(false) => Some("False".into()),
        Value::Null => Some("None".into()),
        _ => None,
    }
}

type R<T> = std::result::Result<T, String>;

/// Why a node could not be resolved, and the node where it went wrong
/// (the start of a chain of interpolations may be elsewhere).
#[derive(Debug, Clone)]
struct Fail {
    at: String,
    msg: String,
}

impl Fail {
    fn new(at: &[String], msg: impl Into<String>) -> Self {
        Fail {
            at: dotted(at),
            msg: msg.into(),
        }
    }

    /// The message as seen from the node `from`.
    fn shown_from(&self, from: &str) -> String {
        if self.at == from {
            self.msg.clone()
        } else {
            format!("through `{}`: {}", self.at, self.msg)
        }
    }
}

/// Where a lookup is while walking towards an interpolation target.
enum Cursor<'v> {
    /// Still in the file's tree, at this path.
    Raw(&'v Value, Vec<String>),
    /// Inside a value that was produced by resolving an interpolation.
    Done(Value),
}

struct Resolver<'v> {
    root: &'v Value,
    /// Resolved interpolation strings by path.
    cache: HashMap<Vec<String>, std::result::Result<Value, Fail>>,
    /// Paths being resolved right now, outermost first (cycle detection).
    active: Vec<Vec<String>>,
    /// Text interpolations have built so far (bounded by MAX_TOTAL).
    built: usize,
}

impl<'v> Resolver<'v> {
    /// Resolves a subtree, recording failures per node instead of failing.
    fn lenient(
        &mut self,
        path: &mut Vec<String>,
        node: &'v Value,
        errors: &mut BTreeMap<String, String>,
    ) -> Value {
        let mut fails = BTreeMap::new();
        let v = self.walk_tree(path, node, &mut fails);
        for (k, f) in fails {
            let shown = f.shown_from(&k);
            errors.insert(k, shown);
        }
        v
    }

    fn walk_tree(
        &mut self,
        path: &mut Vec<String>,
        node: &'v Value,
        fails: &mut BTreeMap<String, Fail>,
    ) -> Value {
        match node {
            Value::String(s) if has_interp(s) => match self.string_at(path, s) {
                Ok(v) => v,
                Err(f) => {
                    fails.insert(dotted(path), f);
                    Value::Null
                }
            },
            Value::Mapping(m) => {
                let mut out = Mapping::new();
                for (k, v) in m {
                    let seg = key_text(k).unwrap_or_else(|| "?".into());
                    path.push(seg);
                    let rv = self.walk_tree(path, v, fails);
                    path.pop();
                    out.insert(k.clone(), rv);
                }
                Value::Mapping(out)
            }
            Value::Sequence(s) => {
                let mut out = Vec::with_capacity(s.len());
                for (i, v) in s.iter().enumerate() {
                    path.push(i.to_string());
                    out.push(self.walk_tree(path, v, fails));
                    path.pop();
                }
                Value::Sequence(out)
            }
            Value::Tagged(t) => {
                let mut t2 = (**t).clone();
                t2.value = self.walk_tree(path, &t.value, fails);
                Value::Tagged(Box::new(t2))
            }
            other => other.clone(),
        }
    }

    /// Resolves a subtree completely or fails (with its first failure).
    fn strict(
        &mut self,
        path: &mut Vec<String>,
        node: &'v Value,
    ) -> std::result::Result<Value, Fail> {
        let mut fails = BTreeMap::new();
        let v = self.walk_tree(path, node, &mut fails);
        match fails.into_values().next() {
            None => Ok(v),
            Some(f) => Err(f),
        }
    }

    /// Resolves the interpolation string found at `path` (memoised).
    fn string_at(&mut self, path: &[String], s: &str) -> std::result::Result<Value, Fail> {
        if let Some(r) = self.cache.get(path) {
            return r.clone();
        }
        if let Some(start) = self.active.iter().position(|p| p == path) {
            let mut chain: Vec<String> = self.active[start..].iter().map(|p| dotted(p)).collect();
            chain.push(dotted(path));
            return Err(Fail::new(
                path,
                format!("interpolation cycle: {}", chain.join(" -> ")),
            ));
        }
        if self.active.len() >= MAX_DEPTH {
            return Err(Fail::new(
                path,
                format!("interpolation chain longer than {MAX_DEPTH}"),
            ));
        }
        self.active.push(path.to_vec());
        let r = match parse_pieces(s) {
            Ok(pieces) => self.evaluate(path, &pieces),
            Err(e) => Err(Fail::new(path, e)),
        };
        self.active.pop();
        self.cache.insert(path.to_vec(), r.clone());
        r
    }

    fn evaluate(&mut self, path: &[String], pieces: &[Piece]) -> std::result::Result<Value, Fail> {
        let v = self.build(path, pieces)?;
        if let Value::String(t) = &v {
            self.built += t.len();
            if self.built > MAX_TOTAL {
                return Err(Fail::new(
                    path,
                    format!(
                        "interpolations build more than {MAX_TOTAL} bytes of text: expected \
                         a config, not a string bomb"
                    ),
                ));
            }
        }
        Ok(v)
    }

    /// The value of one interpolated string.
    fn build(&mut self, path: &[String], pieces: &[Piece]) -> std::result::Result<Value, Fail> {
        if let [Piece::Interp(inner)] = pieces {
            return self.interpolate(path, inner);
        }
        let mut out = String::new();
        for p in pieces {
            match p {
                Piece::Text(t) => out.push_str(t),
                Piece::Interp(inner) => {
                    let v = self.interpolate(path, inner)?;
                    match scalar_text(&v) {
                        Some(t) if out.len() + t.len() > MAX_STRING => {
                            return Err(Fail::new(
                                path,
                                format!(
                                    "the interpolated string passes {MAX_STRING} bytes: \
                                     expected a config value, not a string bomb"
                                ),
                            ))
                        }
                        Some(t) => out.push_str(&t),
                        None => {
                            return Err(Fail::new(
                                path,
                                format!(
                                    "`${{{}}}` is {} and cannot be put into a string",
                                    render(inner),
                                    kind(&v)
                                ),
                            ))
                        }
                    }
                }
            }
        }
        Ok(Value::String(out))
    }

    /// The value `${inner}` refers to, seen from the node at `path`.
    fn interpolate(
        &mut self,
        path: &[String],
        inner: &[Piece],
    ) -> std::result::Result<Value, Fail> {
        let shown = format!("${{{}}}", render(inner));
        // Nested interpolations build the key first.
        let mut key = String::new();
        for p in inner {
            match p {
                Piece::Text(t) => key.push_str(t),
                Piece::Interp(k) => {
                    let v = self.interpolate(path, k)?;
                    let text = scalar_text(&v).ok_or_else(|| {
                        Fail::new(
                            path,
                            format!(
                                "in `{shown}`: the key part `${{{}}}` is {}",
                                render(k),
                                kind(&v)
                            ),
                        )
                    })?;
                    key.push_str(&text);
                }
            }
        }
        let key = key.trim();
        if let Some((name, _)) = key.split_once(':') {
            return Err(Fail::new(
                path,
                format!("`{shown}` uses the custom resolver `{name}`, which is not supported"),
            ));
        }
        let target = absolute(path, key).map_err(|e| Fail::new(path, format!("`{shown}`: {e}")))?;
        match self.value_at(&target)? {
            Ok(v) => Ok(v),
            Err(missing) => Err(Fail::new(path, format!("`{shown}`: {missing}"))),
        }
    }

    /// The resolved value at an absolute path; the inner error is a missing key.
    fn value_at(&mut self, target: &[String]) -> std::result::Result<R<Value>, Fail> {
        let mut cur = Cursor::Raw(self.root, Vec::new());
        for (n, seg) in target.iter().enumerate() {
            let missing = format!("key `{}` not found", target[..=n].join("."));
            let next = match cur {
                Cursor::Raw(node, mut p) => match node {
                    Value::String(s) if has_interp(s) => {
                        let v = self.string_at(&p, s)?;
                        child(&v, seg).cloned().map(Cursor::Done)
                    }
                    _ => child(node, seg).map(|c| {
                        p.push(seg.clone());
                        Cursor::Raw(c, p)
                    }),
                },
                Cursor::Done(v) => child(&v, seg).cloned().map(Cursor::Done),
            };
            match next {
                Some(c) => cur = c,
                None => return Ok(Err(missing)),
            }
        }
        match cur {
            Cursor::Raw(node, mut p) => self.strict(&mut p, node).map(Ok),
            Cursor::Done(v) => Ok(Ok(v)),
        }
    }
}

/// Turns an interpolation key into an absolute path. Relative keys start
/// with dots: one dot is the container of the node being resolved.
fn absolute(path: &[String], key: &str) -> R<Vec<String>> {
    if key.is_empty() {
        return Err("empty interpolation key".into());
    }
    let dots = key.chars().take_while(|&c| c == '.').count();
    let rest = &key[dots..];
    let mut out: Vec<String> = if dots == 0 {
        Vec::new()
    } else {
        // The node's container, then one level up per extra dot.
        let up = dots;
        if up > path.len() {
            return Err(format!("relative key `{key}` goes above the root"));
        }
        path[..path.len() - up].to_vec()
    };
    if rest.is_empty() {
        return Ok(out);
    }
    // `a[0].b` is the same as `a.0.b`.
    let normal = rest.replace('[', ".").replace(']', "");
    for seg in normal.split('.') {
        if seg.is_empty() {
            return Err(format!("malformed key `{key}`"));
        }
        out.push(seg.to_string());
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cfg(text: &str) -> HydraConfig {
        HydraConfig::parse(Path::new("test.yaml"), text).unwrap()
    }

    #[test]
    fn pieces() {
        assert_eq!(parse_pieces("a").unwrap(), vec![Piece::Text("a".into())]);
        assert_eq!(
            parse_pieces("x${a.${b}}y").unwrap(),
            vec![
                Piece::Text("x".into()),
                Piece::Interp(vec![
                    Piece::Text("a.".into()),
                    Piece::Interp(vec![Piece::Text("b".into())])
                ]),
                Piece::Text("y".into())
            ]
        );
        assert_eq!(
            parse_pieces(r"\${a}").unwrap(),
            vec![Piece::Text("${a}".into())]
        );
        assert!(parse_pieces("${a").is_err());
    }

    #[test]
    fn relative_keys() {
        let p: Vec<String> = vec!["a".into(), "b".into(), "c".into()];
        assert_eq!(absolute(&p, ".x").unwrap(), vec!["a", "b", "x"]);
        assert_eq!(absolute(&p, "..x").unwrap(), vec!["a", "x"]);
        assert_eq!(absolute(&p, "x[1].y").unwrap(), vec!["x", "1", "y"]);
        assert!(absolute(&p, "....x").is_err());
        assert!(absolute(&p, "a..b").is_err());
    }

    #[test]
    fn resolves() {
        let c = cfg("
a: 3
b: ${a}
c: ${b}
s: n=${a}, ${t}
t: true
f: 0.5
g: ${f}
m: {x: '${a}', y: [1, '${g}']}
mm: ${m}
n: ${m.y[1]}
k: a
nested: ${${k}}
rel:
  p: 1
  q: ${.p}
  r: ${..a}
esc: \\${a}
");
        assert_eq!(c.usize("b").unwrap(), 3);
        assert_eq!(c.usize("c").unwrap(), 3);
        assert_eq!(c.str("s").unwrap(), "n=3, True");
        assert_eq!(c.f64("g").unwrap(), 0.5);
        assert_eq!(c.usize("mm.x").unwrap(), 3);
        assert_eq!(c.f64("mm.y.1").unwrap(), 0.5);
        assert_eq!(c.f64("n").unwrap(), 0.5);
        assert_eq!(c.usize("nested").unwrap(), 3);
        assert_eq!(c.usize("rel.q").unwrap(), 1);
        assert_eq!(c.usize("rel.r").unwrap(), 3);
        assert_eq!(c.str("esc").unwrap(), "${a}");
        assert_eq!(c.f64("a").unwrap(), 3.0);
        assert!(c.usize("f").is_err());
        assert!(c.lookup("nope").unwrap().is_none());
    }

    #[test]
    fn failures_are_local() {
        let c = cfg("
a: ${b}
b: ${a}
d: ${missing.key}
e: ${now:%Y}
ok: 1
sub:
  x: ${d}
");
        assert_eq!(c.usize("ok").unwrap(), 1);
        let e = c.usize("a").unwrap_err().to_string();
        assert!(e.contains("cycle") && e.contains("a -> b -> a"), "{e}");
        let e = c.usize("d").unwrap_err().to_string();
        assert!(e.contains("missing.key") && e.contains("not found"), "{e}");
        assert!(c
            .str("e")
            .unwrap_err()
            .to_string()
            .contains("resolver `now`"));
        assert!(c.lookup("sub").is_err());
        assert!(c
            .usize("sub.x")
            .unwrap_err()
            .to_string()
            .contains("missing"));
    }

    #[test]
    fn long_chains() {
        let chain = |n: usize| {
            let mut t: String = (0..n).map(|i| format!("a{i}: ${{a{}}}\n", i + 1)).collect();
            t.push_str(&format!("a{n}: 7\n"));
            cfg(&t)
        };
        assert_eq!(chain(40).usize("a0").unwrap(), 7);
        assert!(chain(200)
            .usize("a0")
            .unwrap_err()
            .to_string()
            .contains("longer than"));
        let deep = format!("x: {}y{}", "${".repeat(500), "}".repeat(500));
        assert!(cfg(&deep)
            .str("x")
            .unwrap_err()
            .to_string()
            .contains("nested more than"));
    }
}
