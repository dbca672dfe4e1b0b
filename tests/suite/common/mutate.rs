//! Structure-aware mutation of input files, for the loader fuzzers: every field of a TOML or JSON
//! document in turn replaced by NaN, infinities, huge, negative or zero numbers, empty, long or
//! odd strings, a sibling's value (a duplicate name), a value of the wrong type, or removed; every
//! array emptied, cut to one element or given a duplicate of its first. Each variant says what it
//! changed.
#![allow(dead_code)]

/// A mutated document and what was done to it (`objects[3].position[0] = nan`).
pub struct Variant<T> {
    pub what: String,
    pub value: T,
}

#[derive(Clone, Debug)]
enum Key {
    Field(String),
    Index(usize),
}

fn describe(path: &[Key]) -> String {
    let mut s = String::new();
    for k in path {
        match k {
            Key::Field(f) if s.is_empty() => s.push_str(f),
            Key::Field(f) => {
                s.push('.');
                s.push_str(f);
            }
            Key::Index(i) => s.push_str(&format!("[{i}]")),
        }
    }
    s
}

const NUMBERS: [f64; 9] = [
    f64::NAN,
    f64::INFINITY,
    f64::NEG_INFINITY,
    1e9,
    -1e9,
    -1.0,
    0.0,
    1e-300,
    1e300,
];

fn odd_strings() -> Vec<String> {
    vec![
        String::new(),
        "x".repeat(5000),
        "a, b. c".into(),
        "🍎 äpfel\u{202e}".into(),
        " ".into(),
    ]
}

// ---- TOML --------------------------------------------------------------------------------------

/// Every variant of a TOML document.
pub fn toml_variants(text: &str) -> Vec<Variant<String>> {
    let root: toml::Value = toml::from_str(text).expect("the seed file is TOML");
    let mut out = Vec::new();
    walk(&root, &root, &mut Vec::new(), &toml_replacements, &mut out);
    out.into_iter()
        .filter_map(|v| {
            Some(Variant {
                what: v.what,
                value: toml::to_string(&v.value).ok()?,
            })
        })
        .collect()
}

/// A document tree the mutators walk: TOML and JSON values.
trait Tree: Clone {
    fn child_mut(&mut self, k: &Key) -> Option<&mut Self>;
    /// Removes child `k`; false when there is no such child.
    fn remove(&mut self, k: &Key) -> bool;
    fn children(&self) -> Vec<(Key, &Self)>;
}

impl Tree for toml::Value {
    fn child_mut(&mut self, k: &Key) -> Option<&mut Self> {
        match k {
            Key::Field(f) => self.get_mut(f.as_str()),
            Key::Index(i) => self.get_mut(*i),
        }
    }
    fn remove(&mut self, k: &Key) -> bool {
        match (self, k) {
            (toml::Value::Table(t), Key::Field(f)) => t.remove(f).is_some(),
            (toml::Value::Array(a), Key::Index(i)) if *i < a.len() => {
                a.remove(*i);
                true
            }
            _ => false,
        }
    }
    fn children(&self) -> Vec<(Key, &Self)> {
        match self {
            toml::Value::Table(t) => t.iter().map(|(k, v)| (Key::Field(k.clone()), v)).collect(),
            toml::Value::Array(a) => a
                .iter()
                .enumerate()
                .map(|(i, v)| (Key::Index(i), v))
                .collect(),
            _ => Vec::new(),
        }
    }
}

impl Tree for serde_json::Value {
    fn child_mut(&mut self, k: &Key) -> Option<&mut Self> {
        match k {
            Key::Field(f) => self.get_mut(f.as_str()),
            Key::Index(i) => self.get_mut(*i),
        }
    }
    fn remove(&mut self, k: &Key) -> bool {
        match (self, k) {
            (serde_json::Value::Object(o), Key::Field(f)) => o.remove(f).is_some(),
            (serde_json::Value::Array(a), Key::Index(i)) if *i < a.len() => {
                a.remove(*i);
                true
            }
            _ => false,
        }
    }
    fn children(&self) -> Vec<(Key, &Self)> {
        match self {
            serde_json::Value::Object(o) => {
                o.iter().map(|(k, v)| (Key::Field(k.clone()), v)).collect()
            }
            serde_json::Value::Array(a) => a
                .iter()
                .enumerate()
                .map(|(i, v)| (Key::Index(i), v))
                .collect(),
            _ => Vec::new(),
        }
    }
}

fn at<'a, T: Tree>(v: &'a mut T, path: &[Key]) -> Option<&'a mut T> {
    path.iter().try_fold(v, |v, k| v.child_mut(k))
}

/// What replaces the node at a path (`None`: removed), each with its description.
type Replacements<T> = Vec<(String, Option<T>)>;

/// The replacements for a node: `(root, node, its path)`.
type ReplacementsFor<T> = dyn Fn(&T, &T, &[Key]) -> Replacements<T>;

/// Every node of `root` replaced by each of `replacements(root, node, path)` in turn, and
/// removed.
fn walk<T: Tree>(
    root: &T,
    here: &T,
    path: &mut Vec<Key>,
    replacements: &ReplacementsFor<T>,
    out: &mut Vec<Variant<T>>,
) {
    let mut edits = replacements(root, here, path);
    if !path.is_empty() {
        edits.push(("removed".into(), None));
    }
    for (what, replacement) in edits {
        let mut v = root.clone();
        let done = match (replacement, path.split_last()) {
            (Some(r), _) => at(&mut v, path).map(|node| *node = r).is_some(),
            (None, Some((last, parent))) => at(&mut v, parent).is_some_and(|p| p.remove(last)),
            (None, None) => false,
        };
        if done {
            out.push(Variant {
                what: format!("{} = {what}", describe(path)),
                value: v,
            });
        }
    }
    for (k, child) in here.children() {
        path.push(k);
        walk(root, child, path, replacements, out);
        path.pop();
    }
}

/// The values the same field has elsewhere in the array the path goes through (for duplicates).
fn siblings<T: Tree>(root: &T, path: &[Key]) -> Vec<T> {
    let Some(pos) = path.iter().rposition(|k| matches!(k, Key::Index(_))) else {
        return Vec::new();
    };
    let mut copy = root.clone();
    let Some(array) = at(&mut copy, &path[..pos]) else {
        return Vec::new();
    };
    let rest = &path[pos + 1..];
    let items: Vec<T> = array
        .children()
        .into_iter()
        .map(|(_, v)| v.clone())
        .collect();
    items
        .into_iter()
        .filter_map(|mut item| at(&mut item, rest).cloned())
        .collect()
}

fn toml_replacements(
    root: &toml::Value,
    here: &toml::Value,
    path: &[Key],
) -> Replacements<toml::Value> {
    use toml::Value as V;
    let mut out: Replacements<V> = Vec::new();
    match here {
        V::Integer(_) | V::Float(_) => {
            for x in NUMBERS {
                out.push((format!("{x:e}"), Some(V::Float(x))));
            }
            out.push(("i64::MAX".into(), Some(V::Integer(i64::MAX))));
            out.push(("-1 (integer)".into(), Some(V::Integer(-1))));
            out.push(("a string".into(), Some(V::String("1.0".into()))));
        }
        V::String(_) => {
            for s in odd_strings() {
                let shown: String = s.chars().take(12).collect();
                out.push((format!("{shown:?}"), Some(V::String(s))));
            }
            for s in siblings(root, path).into_iter().take(2) {
                out.push((format!("{s} (a sibling's)"), Some(s)));
            }
            out.push(("a number".into(), Some(V::Integer(7))));
        }
        V::Boolean(b) => {
            out.push((format!("{}", !b), Some(V::Boolean(!b))));
            out.push(("a string".into(), Some(V::String("yes".into()))));
        }
        V::Array(items) => {
            out.push(("[]".into(), Some(V::Array(Vec::new()))));
            if let Some(first) = items.first() {
                let mut dup = items.clone();
                dup.push(first.clone());
                out.push(("its first element repeated".into(), Some(V::Array(dup))));
                if items.len() > 1 {
                    out.push((
                        "only its first element".into(),
                        Some(V::Array(vec![first.clone()])),
                    ));
                }
            }
            out.push(("a string".into(), Some(V::String("x".into()))));
        }
        V::Table(_) if !path.is_empty() => out.push(("a number".into(), Some(V::Integer(1)))),
        _ => {}
    }
    out
}

fn json_replacements(
    _root: &serde_json::Value,
    here: &serde_json::Value,
    path: &[Key],
) -> Replacements<serde_json::Value> {
    use serde_json::{Value as V, json};
    let mut out: Replacements<V> = Vec::new();
    match here {
        V::Number(_) => {
            for x in [1e300, -1e300, 1e9, -1.0, 0.0, 1e-300] {
                out.push((format!("{x:e}"), Some(json!(x))));
            }
            out.push(("u64::MAX".into(), Some(json!(u64::MAX))));
            out.push(("\"NaN\"".into(), Some(json!("NaN"))));
        }
        V::String(_) => {
            for s in odd_strings() {
                let shown: String = s.chars().take(12).collect();
                out.push((format!("{shown:?}"), Some(V::String(s))));
            }
            out.push(("a number".into(), Some(json!(7))));
        }
        V::Bool(b) => out.push((format!("{}", !b), Some(json!(!b)))),
        V::Null => out.push(("a string".into(), Some(json!("x")))),
        V::Array(items) => {
            out.push(("[]".into(), Some(json!([]))));
            if let Some(first) = items.first() {
                let mut dup = items.clone();
                dup.push(first.clone());
                out.push(("its first element repeated".into(), Some(V::Array(dup))));
            }
            out.push(("null".into(), Some(V::Null)));
        }
        V::Object(_) if !path.is_empty() => out.push(("a number".into(), Some(json!(1)))),
        V::Object(_) => {}
    }
    out
}

/// Every variant of a JSON document (JSON has no NaN: huge and tiny numbers stand in, and
/// `"NaN"` as a string of the wrong type).
pub fn json_variants(root: &serde_json::Value) -> Vec<Variant<serde_json::Value>> {
    let mut out = Vec::new();
    walk(root, root, &mut Vec::new(), &json_replacements, &mut out);
    out
}

// ---- text formats ------------------------------------------------------------------------------

/// Every variant of an XML text at the attribute level: each attribute value replaced by odd
/// numbers, the wrong count of numbers, empty or a word; each attribute removed; and each element
/// that spans one line removed or repeated.
pub fn xml_variants(text: &str) -> Vec<Variant<String>> {
    let mut out = Vec::new();
    let mut i = 0;
    while let Some(eq) = text[i..].find("=\"").map(|k| i + k) {
        let start = eq + 2;
        let Some(len) = text[start..].find('"') else {
            break;
        };
        let end = start + len;
        let name_start = text[..eq]
            .rfind(|c: char| c.is_whitespace())
            .map_or(0, |k| k + 1);
        let name = &text[name_start..eq];
        let line = text[..start].matches('\n').count() + 1;
        for value in ["nan", "inf", "1e9", "-1", "0", "", "1 2", "x", "0 0 0 0 0"] {
            out.push(Variant {
                what: format!("line {line}: {name}=\"{value}\""),
                value: format!("{}{value}{}", &text[..start], &text[end..]),
            });
        }
        out.push(Variant {
            what: format!("line {line}: {name} removed"),
            value: format!("{}{}", &text[..name_start], &text[end + 1..]),
        });
        i = end + 1;
    }
    // Whole lines (one-line elements such as <origin .../>, <axis .../>, <limit .../>).
    let lines: Vec<&str> = text.lines().collect();
    for (n, l) in lines.iter().enumerate() {
        let t = l.trim();
        if t.starts_with('<') && t.ends_with("/>") {
            let mut removed = lines.clone();
            removed.remove(n);
            out.push(Variant {
                what: format!("line {}: {t} removed", n + 1),
                value: removed.join("\n"),
            });
            let mut repeated = lines.clone();
            repeated.insert(n, l);
            out.push(Variant {
                what: format!("line {}: {t} repeated", n + 1),
                value: repeated.join("\n"),
            });
        }
    }
    out
}

/// Every variant of a line-based text: each line removed, repeated, cut in half, or replaced by
/// junk.
pub fn line_variants(text: &str) -> Vec<Variant<String>> {
    let lines: Vec<&str> = text.lines().collect();
    let mut out = Vec::new();
    for n in 0..lines.len() {
        let mut edits: Vec<(String, Vec<String>)> = Vec::new();
        let own = |ls: &[&str]| ls.iter().map(|s| s.to_string()).collect::<Vec<_>>();
        let mut removed = own(&lines);
        removed.remove(n);
        edits.push(("removed".into(), removed));
        let mut repeated = own(&lines);
        repeated.insert(n, lines[n].to_string());
        edits.push(("repeated".into(), repeated));
        let mut cut = own(&lines);
        let half: String = lines[n]
            .chars()
            .take(lines[n].chars().count() / 2)
            .collect();
        cut[n] = half;
        edits.push(("cut in half".into(), cut));
        for junk in [
            "\u{0}\u{7f}",
            "expect: nonsense at nowhere",
            ":",
            "user:",
            "answer:",
        ] {
            let mut j = own(&lines);
            j[n] = junk.to_string();
            edits.push((format!("replaced by {junk:?}"), j));
        }
        for (what, ls) in edits {
            out.push(Variant {
                what: format!("line {}: {what}", n + 1),
                value: ls.join("\n") + "\n",
            });
        }
    }
    out
}

/// At most `n` of `items`, evenly spread (all of them when `INTELIPLAN_FUZZ=full`): the turns
/// the fuzzers run on accepted variants are a fixed sample in `make test`.
pub fn sample<T>(items: Vec<T>, n: usize) -> Vec<T> {
    if full() {
        return items;
    }
    spread(items, n)
}

/// Whether this is the long run (`INTELIPLAN_FUZZ=full`).
pub fn full() -> bool {
    std::env::var("INTELIPLAN_FUZZ").is_ok_and(|v| v == "full")
}

/// At most `n` of `items`, evenly spread.
pub fn spread<T>(items: Vec<T>, n: usize) -> Vec<T> {
    if items.len() <= n {
        return items;
    }
    let step = items.len() as f64 / n as f64;
    let mut out = Vec::with_capacity(n);
    for (i, item) in items.into_iter().enumerate() {
        if out.len() < n && i as f64 >= out.len() as f64 * step {
            out.push(item);
        }
    }
    out
}
