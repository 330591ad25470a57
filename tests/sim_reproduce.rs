//! The verdicts in docs/results.md come from code: the verdict rule on known
//! inputs, and a regeneration that must equal the committed file.

use dsmc_can::sim::reproduce::{
    Expect, Outcome, Verdict, check_holds, render_markdown, run_all, thesis_claims, verdict_of,
};

fn outcome(stable: f64, settling: Option<f64>, s_band: Option<f64>, chat: Option<f64>) -> Outcome {
    Outcome {
        label: "x".into(),
        seeds: 10,
        stable_fraction: stable,
        settling,
        iae: None,
        s_band,
        chattering: chat,
        max_u: None,
        lost_sc: 0.0,
        lost_ca: 0.0,
    }
}

#[test]
fn verdict_rule() {
    assert_eq!(verdict_of(&[true, true]), Verdict::Reproduced);
    assert_eq!(verdict_of(&[true, false]), Verdict::Partly);
    assert_eq!(verdict_of(&[false, false]), Verdict::NotReproduced);
    assert_eq!(verdict_of(&[]), Verdict::NotReproduced);
}

#[test]
fn check_rules() {
    let all = [
        outcome(0.9, Some(0.5), Some(0.1), Some(3.0)),
        outcome(0.1, None, None, Some(5.0)),
    ];
    assert!(check_holds(Expect::Stable, &all[0], &all).0);
    assert!(!check_holds(Expect::Stable, &outcome(0.7, None, None, None), &all).0);
    assert!(check_holds(Expect::Unstable, &all[1], &all).0);
    assert!(!check_holds(Expect::Unstable, &outcome(0.3, None, None, None), &all).0);
    assert!(check_holds(Expect::SettlesBy(0.5), &all[0], &all).0);
    assert!(!check_holds(Expect::SettlesBy(0.4), &all[0], &all).0);
    assert!(
        !check_holds(Expect::SettlesBy(10.0), &all[1], &all).0,
        "never settles"
    );
    assert!(check_holds(Expect::SBandWithin(0.1), &all[0], &all).0);
    assert!(!check_holds(Expect::SBandWithin(0.05), &all[0], &all).0);
    assert!(check_holds(Expect::ChatterLessThan { than: 1 }, &all[0], &all).0);
    assert!(!check_holds(Expect::ChatterLessThan { than: 0 }, &all[1], &all).0);
}

#[test]
fn every_claim_config_is_an_example_that_validates() {
    for c in thesis_claims() {
        let p = format!("{}/examples/{}", env!("CARGO_MANIFEST_DIR"), c.config_name);
        let text = std::fs::read_to_string(&p).unwrap();
        assert_eq!(text, c.config, "{} embeds a different text than {p}", c.id);
        for k in &c.cases {
            dsmc_can::config::LoopConfig::parse_with(c.config, None, &k.overrides)
                .unwrap_or_else(|e| panic!("{} / {}: {e}", c.id, k.label));
        }
        for ch in &c.checks {
            assert!(ch.case < c.cases.len());
        }
    }
}

#[test]
fn docs_results_md_is_up_to_date() {
    let results = run_all(&thesis_claims()).unwrap();
    let md = render_markdown(&results);
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/docs/results.md");
    let committed = std::fs::read_to_string(path).unwrap();
    if committed != md {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.keep().join("results.md");
        std::fs::write(&p, &md).unwrap();
        panic!(
            "docs/results.md is stale: run `dsmc reproduce` (fresh copy in {})",
            p.display()
        );
    }
}
