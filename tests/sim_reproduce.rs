//! The verdicts in docs/results.md come from code: the verdict rule on known
//! inputs, and a regeneration that must equal the committed file.

use dsmc_can::sim::reproduce::{
    Expect, Outcome, Verdict, check_holds, render_report, run_all, run_beyond, thesis_claims,
    verdict_of,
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
        max_u_a: None,
        ripple_samples: None,
        ripple: None,
        lost_sc: 0.0,
        lost_ca: 0.0,
    }
}

/// (central, holds) per check.
#[test]
fn verdict_rule() {
    const C: bool = true;
    const B: bool = false;
    assert_eq!(verdict_of(&[(C, true), (B, true)]), Verdict::Reproduced);
    assert_eq!(verdict_of(&[(C, true), (C, false)]), Verdict::Partly);
    assert_eq!(
        verdict_of(&[(C, false), (C, false)]),
        Verdict::NotReproduced
    );
    assert_eq!(verdict_of(&[]), Verdict::NotReproduced);
    assert_eq!(verdict_of(&[(C, true), (B, false)]), Verdict::CentralOnly);
    assert_eq!(
        verdict_of(&[(C, true), (C, false), (B, false)]),
        Verdict::Partly
    );
}

/// Issue 17 item 2: a claim where only the baseline half holds (ch.3 Table 3.2:
/// the proposed law is stable, but the conventional SMC is not unstable and the
/// proposed law does not settle by 1 s) is not reproduced, and says why; the
/// old rule called it "partly reproduced".
#[test]
fn only_the_baseline_holding_is_not_reproduced() {
    let claim = thesis_claims()
        .into_iter()
        .find(|c| c.id == "ch3 Table 3.2")
        .unwrap();
    let roles: Vec<bool> = claim.checks.iter().map(|c| c.central).collect();
    assert_eq!(
        roles,
        [true, false, true],
        "conventional unstable and settling are central"
    );
    let v = verdict_of(&[(true, false), (false, true), (true, false)]);
    assert_eq!(v, Verdict::OnlyBaseline);
    assert_eq!(v.as_str(), "not reproduced (only the baseline holds)");
    // every claim has a central check
    for c in thesis_claims() {
        assert!(c.checks.iter().any(|k| k.central), "{}", c.id);
    }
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
    // a comparison holds only if the other case is stable
    assert!(check_holds(Expect::UnstableWhile { stable: 0 }, &all[1], &all).0);
    let both_bad = [all[1].clone(), all[1].clone()];
    assert!(!check_holds(Expect::UnstableWhile { stable: 0 }, &both_bad[1], &both_bad).0);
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
    let md = render_report(&results, &run_beyond().unwrap());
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

/// Issue 17 item 6: every table row of docs/results.md has as many cells as its
/// header (an unescaped `|s|` in a cell used to split it into three).
#[test]
fn results_md_tables_have_consistent_columns() {
    let md = include_str!("../docs/results.md");
    let cells = |l: &str| {
        let mut n = 0;
        let mut prev = ' ';
        for c in l.chars() {
            if c == '|' && prev != '\\' {
                n += 1;
            }
            prev = c;
        }
        n
    };
    let mut header: Option<usize> = None;
    let mut rows = 0;
    for (i, l) in md.lines().enumerate() {
        if l.starts_with('|') {
            match header {
                None => header = Some(cells(l)),
                Some(h) => {
                    rows += 1;
                    assert_eq!(cells(l), h, "line {}: {l}", i + 1);
                }
            }
        } else {
            header = None;
        }
    }
    assert!(rows > 100, "{rows} table rows checked");
    assert!(
        md.contains("\\|s\\| <= 54.55"),
        "the ch.3 band check, escaped"
    );
}
