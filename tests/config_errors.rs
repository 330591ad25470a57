//! Bad configs give errors naming the full key path, value and allowed range.

use dsmc_can::config::{ConfigErrorKind, LoopConfig};

const BASE: &str = r#"
[plant]
preset = "dc-motor"
x0 = [0.0, 1.0]

[timing]
h = 0.03

[law]
kind = "bartoszewicz"
psi = 1500

[network.sc.delay]
kind = "constant"
value = 0.0064

[sim]
duration = 1.0
"#;

fn err(src: &str, overrides: &[&str]) -> String {
    let o: Vec<String> = overrides.iter().map(|s| s.to_string()).collect();
    match LoopConfig::parse_with(src, Some(std::path::Path::new("cfg.toml")), &o) {
        Ok(_) => panic!("config unexpectedly valid"),
        Err(e) => e.to_string(),
    }
}

#[test]
fn base_is_valid() {
    let c = LoopConfig::from_toml_str(BASE).expect("valid");
    assert_eq!(c.state_dim(), Some(2));
    assert_eq!(c.periods(), 34);
}

#[test]
fn unknown_key_names_path_and_line() {
    let src = BASE.replace("value = 0.0064", "valu = 0.0064");
    let e = LoopConfig::parse_with(&src, None, &[]).unwrap_err();
    assert_eq!(e.key, "network.sc.delay.valu");
    assert!(matches!(e.kind, ConfigErrorKind::UnknownKey { .. }));
    assert_eq!(e.line, Some(15), "{e}");
    let src = BASE.replace("[timing]", "[timing]\nhh = 1");
    let m = err(&src, &[]);
    assert!(m.contains("unknown key `timing.hh`"), "{m}");
    assert!(m.starts_with("cfg.toml:"), "{m}");
}

#[test]
fn out_of_range_values() {
    let m = err(BASE, &["timing.h=-0.03"]);
    assert!(
        m.contains("timing.h = -0.03 is out of range: must be > 0"),
        "{m}"
    );
    let m = err(&BASE.replace("psi = 1500", "psi = -0.5"), &[]);
    assert!(m.contains("law.psi = -0.5") && m.contains("> 0"), "{m}");
    let m = err(
        &BASE
            .replace("psi = 1500", "q = 40.0\nepsilon = 1.0")
            .replace("bartoszewicz", "gao"),
        &[],
    );
    assert!(m.contains("law.q = 40") && m.contains("1 - q*h"), "{m}");
    let m = err(BASE, &["network.sc.delay.value=0.05"]);
    assert!(
        m.contains("network.sc.delay.value = 0.05") && m.contains("< timing.h"),
        "{m}"
    );
    let m = err(BASE, &["network.ca.loss={kind=\"bernoulli\",p=1.5}"]);
    assert!(
        m.contains("network.ca.loss.p = 1.5") && m.contains("p ≤ 1"),
        "{m}"
    );
    let m = err(BASE, &["law.u_max=0"]);
    assert!(m.contains("law.u_max = 0") && m.contains("> 0"), "{m}");
    let m = err(BASE, &["network.packets=3"]);
    assert!(
        m.contains("network.packets = 3") && m.contains("n = 2"),
        "{m}"
    );
    let m = err(BASE, &["can.base_id=0x7f0"]);
    assert!(m.contains("can.base_id = 0x7f0"), "{m}");
}

#[test]
fn wrong_x0_length() {
    let m = err(
        &BASE.replace("x0 = [0.0, 1.0]", "x0 = [0.0, 1.0, 2.0]"),
        &[],
    );
    assert!(
        m.contains("plant.x0 = [0.0, 1.0, 2.0] (length 3)") && m.contains("length n = 2"),
        "{m}"
    );
    assert!(m.starts_with("cfg.toml:4:"), "line of plant.x0: {m}");
}

#[test]
fn overrides_apply_before_validation() {
    let c = LoopConfig::parse_with(
        BASE,
        None,
        &[
            "sim.seed=42".into(),
            "law.psi=100".into(),
            "title=hello".into(),
        ],
    )
    .unwrap();
    assert_eq!(c.sim.seed, 42);
    assert!(matches!(c.law, dsmc_can::config::LawSpec::Bartoszewicz { psi, .. } if psi == 100.0));
    assert_eq!(c.title, "hello");
    let m = err(BASE, &["nokey"]);
    assert!(m.contains("expected key=value"), "{m}");
    let m = err(BASE, &["sim.bogus=1"]);
    assert!(m.contains("sim.bogus") || m.contains("bogus"), "{m}");
}

#[test]
fn gateway_rules_collide() {
    let src = format!(
        "{BASE}\n[[gateway.rules]]\nid = 0x100\ndirection = \"a-to-b\"\n[[gateway.rules]]\nid = 0x100\n\
            direction = \"both\"\n"
    );
    let m = err(&src, &[]);
    assert!(
        m.contains("gateway.rules[1].id") && m.contains("collides"),
        "{m}"
    );
}

#[test]
fn every_example_parses_and_validates() {
    let mut n = 0;
    for e in std::fs::read_dir(concat!(env!("CARGO_MANIFEST_DIR"), "/examples")).unwrap() {
        let p = e.unwrap().path();
        if p.extension().is_some_and(|x| x == "toml") {
            LoopConfig::from_file(&p).unwrap_or_else(|e| panic!("{e}"));
            n += 1;
        }
    }
    assert!(n >= 1);
}

#[test]
fn config_echo_round_trips() {
    // summary.json echoes the config; the echo must parse back to the same config
    for name in [
        "ch6_random_delay_loss.toml",
        "ch7_multi_packet.toml",
        "ch5_multirate.toml",
        "ch3_dc_motor_gao.toml",
    ] {
        let p = format!("{}/examples/{name}", env!("CARGO_MANIFEST_DIR"));
        let c = LoopConfig::from_file(&p).unwrap();
        let text = toml::to_string(&c).unwrap();
        let back =
            LoopConfig::from_toml_str(&text).unwrap_or_else(|e| panic!("{name}: {e}\n{text}"));
        assert_eq!(back, c, "{name}");
        let json = serde_json::to_string(&c).unwrap();
        let back: LoopConfig = serde_json::from_str(&json).unwrap();
        assert_eq!(back, c, "{name} (json)");
    }
}

/// Issue 17 item 10: ᾱ = 0.5 passed the config's [0, 1) check and was refused
/// later by the law build as `alpha_bar`, with neither the `law.` prefix nor a line.
#[test]
fn alpha_bar_at_the_law_limit_names_the_dotted_key_and_the_line() {
    let src = BASE.replace(
        "kind = \"bartoszewicz\"\npsi = 1500",
        "kind = \"random-delay\"\npsi = 10\nalpha_bar = 0.5",
    );
    let m = err(&src, &[]);
    assert!(
        m.starts_with("cfg.toml:12: law.alpha_bar = 0.5 is out of range: must be in [0, 0.5)"),
        "{m}"
    );
    let m = err(
        &src.replace("alpha_bar = 0.5", "alpha_bar = 0.3"),
        &["law.alpha_bar=0.7"],
    );
    assert!(m.contains("law.alpha_bar = 0.7 is out of range"), "{m}");
}

/// A law error found only when the law is built (it needs the design) names the
/// dotted key; `locate` adds the file and line.
#[test]
fn a_law_build_error_names_the_dotted_key_and_locate_adds_the_line() {
    use dsmc_can::closedloop::Design;
    // Multirate with Λ = 2 = n passes the config check; measuring the velocity
    // only (C = [1, 0]) leaves the position unobservable, found at build time.
    let src = BASE
        .replace(
            "kind = \"bartoszewicz\"\npsi = 1500",
            "kind = \"multirate\"\npsi = 10\nlambda = 2",
        )
        .replace(
            "preset = \"dc-motor\"",
            "a = [[-201.0, 0.0], [1.0, 0.0]]\nb = [1.0, 0.0]\nc = [1.0, 0.0]",
        );
    let cfg = match LoopConfig::parse_with(&src, None, &[]) {
        Ok(c) => c,
        Err(e) => panic!("{e}"),
    };
    let design = Design::new(&cfg).unwrap();
    let e = match cfg.build_law(&design.law_context()) {
        Ok(_) => panic!("law unexpectedly built"),
        Err(e) => e,
    };
    assert_eq!(e.key, "law.lambda", "{e}");
    let m = e
        .locate(&src, Some(std::path::Path::new("cfg.toml")))
        .to_string();
    assert!(m.starts_with("cfg.toml:"), "{m}");
    assert!(m.contains(": law.lambda = 2 is out of range"), "{m}");
}
