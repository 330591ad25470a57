//! docs/config.md documents every key the examples use (and the table keys of a full config).

fn leaf_keys(prefix: &str, v: &toml::Value, out: &mut Vec<String>) {
    match v {
        toml::Value::Table(t) => {
            for (k, v) in t {
                let p = if prefix.is_empty() {
                    k.clone()
                } else {
                    format!("{prefix}.{k}")
                };
                leaf_keys(&p, v, out);
            }
        }
        toml::Value::Array(a) if a.iter().all(|x| x.is_table()) && !a.is_empty() => {
            for (i, x) in a.iter().enumerate() {
                leaf_keys(&format!("{prefix}[{i}]"), x, out);
            }
        }
        _ => out.push(prefix.to_string()),
    }
}

/// `network.sc.delay.value` is documented as `delay.value` in the delay table, etc.
fn documented(doc: &str, key: &str) -> bool {
    let key = key.replace("[0]", "[i]").replace("[1]", "[i]");
    if doc.contains(&format!("`{key}`")) || doc.contains(&format!("`{key}`,")) {
        return true;
    }
    for family in ["delay.", "loss."] {
        if let Some(pos) = key.find(family) {
            let tail = &key[pos..];
            if doc.contains(&format!("`{tail}`")) {
                return true;
            }
        }
    }
    if key == "network.total.kind" || key.starts_with("network.total.") {
        let tail = key.trim_start_matches("network.total.");
        return doc.contains(&format!("`delay.{tail}`"));
    }
    // keys listed in a combined cell: `a`, `b` or `disturbance.amplitude`, `disturbance.freq`
    doc.contains(&format!("`{key}`"))
}

#[test]
fn every_example_key_is_documented() {
    let doc =
        std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/docs/config.md")).unwrap();
    let mut missing = Vec::new();
    let mut seen = 0;
    for e in std::fs::read_dir(concat!(env!("CARGO_MANIFEST_DIR"), "/examples")).unwrap() {
        let p = e.unwrap().path();
        if p.extension().is_none_or(|x| x != "toml") {
            continue;
        }
        let v: toml::Value = toml::from_str(&std::fs::read_to_string(&p).unwrap()).unwrap();
        let mut keys = Vec::new();
        leaf_keys("", &v, &mut keys);
        for k in keys {
            seen += 1;
            if !documented(&doc, &k) {
                missing.push(format!(
                    "{} ({})",
                    k,
                    p.file_name().unwrap().to_string_lossy()
                ));
            }
        }
    }
    assert!(seen > 50);
    assert!(
        !documented(&doc, "sim.bogus_key") && !documented(&doc, "network.sc.delay.bogus"),
        "the check must be able to fail"
    );
    assert!(missing.is_empty(), "undocumented keys: {missing:?}");
}

#[test]
fn every_section_of_a_full_config_is_documented() {
    // serialise a config with every section present and check each top-level and second-level key
    let src = include_str!("../examples/ch6_random_delay_loss.toml");
    let cfg = dsmc_can::config::LoopConfig::from_toml_str(src).unwrap();
    let v = toml::Value::try_from(&cfg).unwrap();
    let doc =
        std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/docs/config.md")).unwrap();
    let t = v.as_table().unwrap();
    for (section, body) in t {
        if let Some(tb) = body.as_table() {
            assert!(
                doc.contains(&format!("[{section}]")) || doc.contains(&format!("`{section}.")),
                "section {section} undocumented"
            );
            for k in tb.keys() {
                let key = format!("{section}.{k}");
                assert!(
                    documented(&doc, &key) || doc.contains(&format!("`{key}")),
                    "{key} undocumented"
                );
            }
        }
    }
}
