//! The TOML source of a config: `--set key=value` overrides, and the mapping
//! of keys and parse errors back to their lines in the file.

use super::{ConfigError, ConfigErrorKind};
use std::ops::Range;

/// Apply one `key.path=value` override to a parsed table. The value is parsed
/// as a TOML value; if that fails it is taken as a bare string.
pub fn apply_override(table: &mut toml::Table, spec: &str) -> Result<(), ConfigError> {
    let bad = |key: &str, m: String| ConfigError {
        file: None,
        line: None,
        key: key.to_string(),
        kind: ConfigErrorKind::Override(m),
    };
    let (key, raw) = spec
        .split_once('=')
        .ok_or_else(|| bad(spec, "expected key=value".into()))?;
    let key = key.trim();
    let raw = raw.trim();
    if key.is_empty() {
        return Err(bad(spec, "empty key".into()));
    }
    let value: toml::Value = match toml::from_str::<toml::Table>(&format!("v = {raw}")) {
        Ok(mut t) => t.remove("v").unwrap_or(toml::Value::String(raw.into())),
        Err(_) => toml::Value::String(raw.to_string()),
    };
    let parts: Vec<&str> = key.split('.').collect();
    let mut cur = table;
    for (i, part) in parts.iter().enumerate() {
        let last = i + 1 == parts.len();
        let (name, index) = match part.split_once('[') {
            Some((n, rest)) => {
                let idx: usize = rest
                    .trim_end_matches(']')
                    .parse()
                    .map_err(|_| bad(key, format!("bad index in `{part}`")))?;
                (n, Some(idx))
            }
            None => (*part, None),
        };
        if name.is_empty() {
            return Err(bad(key, "empty path component".into()));
        }
        if last && index.is_none() {
            cur.insert(name.to_string(), value);
            return Ok(());
        }
        let entry = cur
            .entry(name.to_string())
            .or_insert_with(|| toml::Value::Table(toml::Table::new()));
        let target = match index {
            None => entry,
            Some(idx) => {
                let arr = entry
                    .as_array_mut()
                    .ok_or_else(|| bad(key, format!("`{name}` is not a list")))?;
                let len = arr.len();
                let slot = arr.get_mut(idx).ok_or_else(|| {
                    bad(
                        key,
                        format!("index {idx} out of range (list has {len} entries)"),
                    )
                })?;
                if last {
                    *slot = value;
                    return Ok(());
                }
                slot
            }
        };
        cur = match target {
            toml::Value::Table(t) => t,
            other => {
                return Err(bad(
                    key,
                    format!("`{name}` is a {} not a table", other.type_str()),
                ));
            }
        };
    }
    Ok(())
}

pub(super) fn from_toml_error(e: &toml::de::Error, src: &str) -> ConfigError {
    let msg = e.message().trim().to_string();
    let span = e.span();
    let line = span
        .as_ref()
        .filter(|_| !src.is_empty())
        .map(|s| line_of_offset(src, s.start));
    let mut key = span
        .as_ref()
        .filter(|_| !src.is_empty())
        .map(|s| key_path_at(src, s.clone()))
        .unwrap_or_default();
    if let Some(rest) = msg.strip_prefix("unknown field `") {
        let field = rest.split('`').next().unwrap_or("");
        let allowed = rest
            .split_once("expected ")
            .map(|x| x.1.to_string())
            .unwrap_or_default();
        // The span points at the key itself, or (for tagged enums) at its table.
        let mut line = line;
        if !key.ends_with(field) {
            key = if key.is_empty() {
                field.to_string()
            } else {
                format!("{key}.{field}")
            };
            line = line_of_key(src, &key).or(line);
        }
        return ConfigError {
            file: None,
            line,
            key,
            kind: ConfigErrorKind::UnknownKey { allowed },
        };
    }
    if let Some(rest) = msg.strip_prefix("missing field `") {
        let field = rest.split('`').next().unwrap_or("");
        let key = if key.is_empty() {
            field.to_string()
        } else {
            format!("{key}.{field}")
        };
        return ConfigError {
            file: None,
            line,
            key,
            kind: ConfigErrorKind::Parse("missing required key".into()),
        };
    }
    ConfigError {
        file: None,
        line,
        key,
        kind: ConfigErrorKind::Parse(msg),
    }
}

fn line_of_offset(src: &str, off: usize) -> usize {
    src[..off.min(src.len())]
        .bytes()
        .filter(|b| *b == b'\n')
        .count()
        + 1
}

/// Dotted key of the item at `span`: the last `[table]` header before it plus
/// the key(s) on its line. Good for the flat layout our examples use.
fn key_path_at(src: &str, span: Range<usize>) -> String {
    let start = span.start.min(src.len());
    let line_start = src[..start].rfind('\n').map_or(0, |i| i + 1);
    let line_end = src[start..].find('\n').map_or(src.len(), |i| start + i);
    let line = &src[line_start..line_end];
    let header = current_header(&src[..line_start]);
    let trimmed = line.trim_start();
    if trimmed.starts_with('[') {
        return trimmed
            .trim_matches(|c| c == '[' || c == ']' || c == ' ')
            .to_string();
    }
    let mut parts: Vec<String> = Vec::new();
    if !header.is_empty() {
        parts.push(header);
    }
    if let Some((k, _)) = line.split_once('=') {
        parts.push(clean_key(k));
    }
    // Span inside an inline table: add the key just before it.
    let col = start - line_start;
    if let Some(eq) = line.find('=')
        && col > eq
        && line[..col.min(line.len())].contains('{')
    {
        let tok = &src[span.clone()];
        let tok = clean_key(tok.split('=').next().unwrap_or(tok));
        if !tok.is_empty()
            && !tok.starts_with('{')
            && tok
                .chars()
                .all(|c| c.is_alphanumeric() || c == '_' || c == '-' || c == '.')
        {
            parts.push(tok);
        }
    }
    parts.join(".")
}

fn clean_key(k: &str) -> String {
    k.trim()
        .trim_matches('"')
        .split('.')
        .map(|p| p.trim().trim_matches('"'))
        .collect::<Vec<_>>()
        .join(".")
}

fn current_header(before: &str) -> String {
    let mut header = String::new();
    let mut counts: std::collections::HashMap<String, usize> = Default::default();
    for l in before.lines() {
        let t = l.trim();
        if let Some(inner) = t.strip_prefix("[[").and_then(|r| r.split("]]").next()) {
            let name = clean_key(inner);
            let c = counts.entry(name.clone()).or_insert(0);
            header = format!("{name}[{c}]");
            *c += 1;
        } else if let Some(inner) = t.strip_prefix('[').and_then(|r| r.split(']').next()) {
            header = clean_key(inner);
        }
    }
    header
}

/// Best-effort line of a dotted key (`network.sc.delay.value`) in the source.
pub fn line_of_key(src: &str, key: &str) -> Option<usize> {
    let key = key.split('[').next().unwrap_or(key);
    let mut header = String::new();
    for (i, l) in src.lines().enumerate() {
        let t = l.trim();
        if t.starts_with('#') || t.is_empty() {
            continue;
        }
        if t.starts_with("[[") || t.starts_with('[') {
            header = clean_key(t.trim_matches(|c| c == '[' || c == ']'));
            if header == key {
                return Some(i + 1);
            }
            continue;
        }
        if let Some((k, _)) = t.split_once('=') {
            let k = clean_key(k);
            let full = if header.is_empty() {
                k.clone()
            } else {
                format!("{header}.{k}")
            };
            if full == key || (key.starts_with(&format!("{full}.")) && t.contains('{')) {
                return Some(i + 1);
            }
        }
    }
    None
}
