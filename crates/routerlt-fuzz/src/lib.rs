//! Input mutators for the proptest fuzzing of every reader (traces, stabilize lines, ETA.json, report.json, the
//! LeRobot dataset, safetensors checkpoints). A dev-dependency only: the fuzz tests of each crate draw the mutation
//! parameters with proptest and call these, so every reader is attacked by the same structural and byte edits
//! while each test keeps its own edge values.

use serde_json::Value;

/// Every JSON pointer inside `v`, children before their parent, the root (`""`) last.
pub fn pointers(v: &Value) -> Vec<String> {
    fn walk(v: &Value, at: String, out: &mut Vec<String>) {
        match v {
            Value::Object(m) => {
                for (k, x) in m {
                    walk(x, format!("{at}/{}", k.replace('~', "~0").replace('/', "~1")), out);
                }
            }
            Value::Array(a) => {
                for (i, x) in a.iter().enumerate() {
                    walk(x, format!("{at}/{i}"), out);
                }
            }
            _ => {}
        }
        out.push(at);
    }
    let mut out = Vec::new();
    walk(v, String::new(), &mut out);
    out
}

/// What op 3 of [`mutate_value`] does.
#[derive(Clone, Copy, Debug)]
pub enum Op3<'a> {
    /// Multiply a number by one of these factors (a non-finite product becomes `null`).
    Scale(&'a [f64]),
    /// Rename an object key to one of these names.
    Rename(&'a [&'a str]),
}

/// One structural mutation of `v` at its `target`-th value (mod the number of values): `op` 0 replaces it by
/// `edges[pick]`, 1 removes it from its parent, 2 adds `edges[pick]` next to it (a new `<key>_extra` key or array
/// element), 3 applies `op3`. `edges` must not be empty.
pub fn mutate_value(v: &mut Value, target: usize, op: u8, pick: usize, edges: &[Value], op3: Op3<'_>) {
    let ps = pointers(v);
    let p = &ps[target % ps.len()];
    let edge = edges[pick % edges.len()].clone();
    let (parent, key) = match p.rfind('/') {
        Some(i) => (&p[..i], p[i + 1..].replace("~1", "/").replace("~0", "~")),
        None => ("", String::new()),
    };
    match op % 4 {
        0 => {
            if let Some(x) = v.pointer_mut(p) {
                *x = edge;
            }
        }
        1 => match v.pointer_mut(parent) {
            Some(Value::Object(m)) => {
                m.remove(&key);
            }
            Some(Value::Array(a)) => {
                if let Ok(i) = key.parse::<usize>()
                    && i < a.len()
                {
                    a.remove(i);
                }
            }
            _ => {}
        },
        2 => match v.pointer_mut(parent) {
            Some(Value::Object(m)) => {
                m.insert(format!("{key}_extra"), edge);
            }
            Some(Value::Array(a)) => a.push(edge),
            _ => {}
        },
        _ => match op3 {
            Op3::Scale(factors) => {
                if let Some(x) = v.pointer_mut(p)
                    && let Some(f) = x.as_f64()
                {
                    let scaled = f * factors[pick % factors.len()];
                    *x = serde_json::Number::from_f64(scaled).map_or(Value::Null, Value::Number);
                }
            }
            Op3::Rename(names) => {
                if let Some(Value::Object(m)) = v.pointer_mut(parent)
                    && let Some(x) = m.remove(&key)
                {
                    m.insert(names[pick % names.len()].to_string(), x);
                }
            }
        },
    }
}

/// Byte edits `(position, op, byte)`: op 0 sets the byte, 1 flips bit `byte % 8`, 2 inserts, 3 deletes, 4
/// truncates there, and — when `words` is not empty — 5 overwrites the bytes there with `words[byte]` (a length or
/// offset edge value, little-endian), so there are 5 ops or 6. `at(position, len)` maps a position to an index
/// below `len` (a test aims half its edits at a header or a footer this way). An empty input gets `byte` pushed.
pub fn mutate_bytes(
    bytes: &mut Vec<u8>,
    edits: &[(usize, u8, u8)],
    at: impl Fn(usize, usize) -> usize,
    words: &[Vec<u8>],
) {
    let ops = if words.is_empty() { 5 } else { 6 };
    for &(pos, op, b) in edits {
        if bytes.is_empty() {
            bytes.push(b);
            continue;
        }
        let n = bytes.len();
        let i = at(pos, n);
        match op % ops {
            0 => bytes[i] = b,
            1 => bytes[i] ^= 1 << (b % 8),
            2 => bytes.insert(i, b),
            3 => {
                bytes.remove(i);
            }
            4 => bytes.truncate(i),
            _ => {
                for (k, x) in words[b as usize % words.len()].iter().enumerate() {
                    if i + k < n {
                        bytes[i + k] = *x;
                    }
                }
            }
        }
    }
}

/// [`mutate_bytes`]' position map that spreads edits uniformly.
pub fn anywhere(pos: usize, len: usize) -> usize {
    pos % len
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    #[test]
    fn pointers_name_every_value_children_first() {
        let v = json!({"a": [1, {"b/c": 2}], "d": 3});
        assert_eq!(pointers(&v), ["/a/0", "/a/1/b~1c", "/a/1", "/a", "/d", ""]);
    }

    #[test]
    fn each_structural_op_does_what_it_says() {
        let edges = [json!("E")];
        let base = json!({"a": 2, "b": [1, 2]});
        let mut v = base.clone();
        mutate_value(&mut v, 0, 0, 0, &edges, Op3::Scale(&[10.0]));
        assert_eq!(v, json!({"a": "E", "b": [1, 2]}));
        let mut v = base.clone();
        mutate_value(&mut v, 1, 1, 0, &edges, Op3::Scale(&[10.0]));
        assert_eq!(v, json!({"a": 2, "b": [2]}));
        let mut v = base.clone();
        mutate_value(&mut v, 0, 2, 0, &edges, Op3::Scale(&[10.0]));
        assert_eq!(v, json!({"a": 2, "a_extra": "E", "b": [1, 2]}));
        let mut v = base.clone();
        mutate_value(&mut v, 0, 3, 0, &edges, Op3::Scale(&[10.0]));
        assert_eq!(v, json!({"a": 20.0, "b": [1, 2]}));
        let mut v = base;
        mutate_value(&mut v, 0, 3, 0, &edges, Op3::Rename(&["z"]));
        assert_eq!(v, json!({"z": 2, "b": [1, 2]}));
    }

    #[test]
    fn byte_ops_and_edge_words() {
        let mut b = vec![0u8, 0, 0, 0];
        mutate_bytes(&mut b, &[(1, 0, 7), (2, 1, 3), (0, 3, 0)], anywhere, &[]);
        assert_eq!(b, [7, 8, 0]);
        mutate_bytes(&mut b, &[(0, 5, 0)], anywhere, &[vec![0xaa, 0xbb, 0xcc, 0xdd]]);
        assert_eq!(b, [0xaa, 0xbb, 0xcc], "a word is cut at the end of the input");
        mutate_bytes(&mut b, &[(1, 4, 0)], anywhere, &[]);
        assert_eq!(b, [0xaa]);
        let mut e = Vec::new();
        mutate_bytes(&mut e, &[(5, 0, 9)], anywhere, &[]);
        assert_eq!(e, [9]);
    }
}
