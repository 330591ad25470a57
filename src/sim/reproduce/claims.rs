//! The thesis's claims as data (chapters 3–7): configs, cases and checks.

use super::*;

fn sets(v: &[&str]) -> Vec<String> {
    v.iter().map(|s| s.to_string()).collect()
}

fn tau_split(tau_ms: f64) -> Vec<String> {
    let half = tau_ms / 2000.0;
    vec![
        format!("network.sc.delay.value={half}"),
        format!("network.ca.delay.value={half}"),
    ]
}

fn case(label: &'static str, overrides: Vec<String>) -> Case {
    Case { label, overrides }
}

/// A check of the claim's central assertion.
fn chk(case: usize, expect: Expect) -> Check {
    Check {
        case,
        expect,
        central: true,
    }
}

/// A baseline check: what any working controller shows (e.g. stability in the
/// nominal, least demanding case).
fn base(case: usize, expect: Expect) -> Check {
    Check {
        case,
        expect,
        central: false,
    }
}

fn loss_both(p: f64, law_alpha: bool) -> Vec<String> {
    let mut v = vec![
        format!("network.sc.loss={{kind=\"bernoulli\",p={p}}}"),
        format!("network.ca.loss={{kind=\"bernoulli\",p={p}}}"),
    ];
    if law_alpha {
        // the law refuses alpha_bar >= 0.5 (surface root -a/(1-a) on the unit circle)
        let a = if p >= 0.5 { 0.49 } else { p };
        v.push(format!("law.alpha_bar={a}"));
        v.push(format!("actuator.beta_bar={p}"));
    }
    v
}

/// The thesis's experiments.
pub fn thesis_claims() -> Vec<Claim> {
    use Expect::*;
    let ch3 = include_str!("../../../examples/ch3_dc_motor_gao.toml");
    let ch4 = include_str!("../../../examples/ch4_dc_motor_bartoszewicz.toml");
    let wu = include_str!("../../../examples/ch4_wu_chen.toml");
    let can = include_str!("../../../examples/ch4_truetime_can.toml");
    let eth = include_str!("../../../examples/ch4_truetime_ethernet.toml");
    let ch5 = include_str!("../../../examples/ch5_multirate.toml");
    let ch6 = include_str!("../../../examples/ch6_random_delay_loss.toml");
    let ch6r = include_str!("../../../examples/ch6_reversed_probability.toml");
    let ch7 = include_str!("../../../examples/ch7_multi_packet.toml");
    let conventional = |q: f64, e: f64| {
        sets(&[
            &format!("law={{kind=\"conventional\",q={q},epsilon={e}}}"),
            "actuator={kind=\"none\"}",
        ])
    };
    let uncompensated = || sets(&["law.compensator=\"none\"", "actuator={kind=\"none\"}"]);
    let tt_loss = |p: f64| vec![format!("network.sc.loss={{kind=\"bernoulli\",p={p}}}")];
    // the ch4 TrueTime CAN and Ethernet claims run the same cases and checks
    let truetime_cases = || {
        vec![
            case("no loss", vec![]),
            case("10 % loss", tt_loss(0.1)),
            case("30 % loss", tt_loss(0.3)),
            case("50 % loss", tt_loss(0.5)),
            case(
                "uncompensated (conventional surface, same law)",
                uncompensated(),
            ),
            case(
                "conventional Gao SMC, ch.3 q and ε",
                conventional(30.0, 2000.0),
            ),
        ]
    };
    let truetime_checks = || {
        vec![
            base(0, Stable),
            chk(0, SettlesBy(1.0)),
            chk(1, Stable),
            chk(2, Stable),
            chk(3, Unstable),
            chk(4, UnstableWhile { stable: 0 }),
        ]
    };
    vec![
        Claim {
            id: "ch3 Table 3.1",
            source: "§3.6.2, Table 3.1, Figs. 3.6–3.10",
            statement: "The switching DSMC (Gao law, Thiran surface 3.10, actuator 3.33) with q = 30, ε = \
                2000 is stable for total delays 12.8, 24 and 28 ms (τsc = τca = τ/2), with s(k) within the \
                    quasi-sliding band (3.21), |s(k)| ≤ εh/(2 − qh) (the text prints the band as |s(k)| ≤ 5; \
                        (3.21) gives 54.5).",
            config_name: "ch3_dc_motor_gao.toml",
            config: ch3,
            cases: vec![
                case("τ = 12.8 ms", tau_split(12.8)),
                case("τ = 24 ms", tau_split(24.0)),
                case("τ = 28 ms", tau_split(28.0)),
            ],
            checks: vec![
                chk(0, Stable),
                chk(1, Stable),
                chk(2, Stable),
                chk(0, SBandWithin(GAO_BAND)),
                chk(1, SBandWithin(GAO_BAND)),
                chk(2, SBandWithin(GAO_BAND)),
            ],
            alternatives: vec![2],
            notes: "The printed band |s| ≤ 5 does not follow from (3.21): εh/(2 − qh) = 60/1.1 = 54.5 for q \
                = 30, ε = 2000, h = 0.03 (control::band); we check against 54.5, and those checks hold. Gao's \
                    law makes s(k) alternate around 0 by design (the two-cycle of amplitude εh/(2 − qh) \
                        without disturbance); with CsG = 0.0164 the switching term εh/(CsG) ≈ 3650 V makes u \
                            swing by thousands of volts every period, and the position ripples between the \
                                samples: over the last 10 % of the run max |e| is {ripple:0} % of the step at \
                                    12.8 ms, {ripple:1} % at 24 ms and {ripple:2} % at 28 ms (at the sampling \
                                        instants {ripple_samples:0}, {ripple_samples:1} and {ripple_samples:2} \
                                            %: at 12.8 ms the samples fall near the ripple's zero crossings and \
                                                hide it). Every delay therefore fails the 5 % final-error \
                                                    clause; an earlier version of this report, judging the \
                                                        samples only, called 12.8 ms stable. That is what \
                                                            'unstable' means in these rows: a bounded limit \
                                                                cycle, not divergence.",
            stated_design: Some("design={method=\"dlqr\",q=[1000.0,1000.0],r=1.0}"),
        },
        Claim {
            id: "ch3 Table 3.2",
            source: "§3.6.2, Table 3.2, Fig. 3.11",
            statement: "At τ = 12.8 ms the conventional SMC (surface Cs x(k − τ'), no compensation) is \
                unstable with high chattering, while the proposed switching DSMC is stable with settling \
                    time 1 s.",
            config_name: "ch3_dc_motor_gao.toml",
            config: ch3,
            cases: vec![
                case("conventional SMC", conventional(30.0, 2000.0)),
                case("proposed (Gao + Thiran)", vec![]),
            ],
            checks: vec![
                chk(0, UnstableWhile { stable: 1 }),
                base(1, Stable),
                chk(1, SettlesBy(1.0)),
            ],
            alternatives: vec![],
            notes: "We cannot reproduce the comparison (Fig. 3.11). On the printed DC-motor model the \
                velocity mode e^{−201 t} decays to 0.28 within τsc = 6.4 ms and the position moves little, so \
                    the uncompensated sample is close to x(k), and the Gao limit cycle (amplitude set by ε) \
                        dominates both laws: between the samples the position ripples by {ripple:0} % of the \
                            step with the conventional SMC and {ripple:1} % with the proposed law ({ripple_samples:0} \
                                and {ripple_samples:1} % at the samples). Both fail our stability rule by the same \
                                    bounded ripple, neither diverges, and neither settles into a 2 % band: the \
                                        conventional SMC's 'instability' cannot be told from the proposed law's, \
                                            so the comparison does not hold, and the proposed law's stability \
                                                (the baseline) does not either.",
            stated_design: Some("design={method=\"dlqr\",q=[1000.0,1000.0],r=1.0}"),
        },
        Claim {
            id: "ch4 DC motor",
            source: "§4.4.2, Figs. 4.14–4.18",
            statement: "The non-switching DSMC (Bartoszewicz law, ψ = 1500) controls the DC motor for total \
                delays 10, 18 and 28 ms, with s(k) within |s(k)| ≤ 0.2.",
            config_name: "ch4_dc_motor_bartoszewicz.toml",
            config: ch4,
            cases: vec![
                case("τ = 10 ms", tau_split(10.0)),
                case("τ = 18 ms", tau_split(18.0)),
                case("τ = 28 ms", tau_split(28.0)),
            ],
            checks: vec![
                chk(0, Stable),
                chk(1, Stable),
                chk(2, Stable),
                chk(0, SBandWithin(0.2)),
                chk(1, SBandWithin(0.2)),
                chk(2, SBandWithin(0.2)),
            ],
            alternatives: vec![2],
            notes: "1 − αz⁻¹ is not a delay operator: its DC gain is 1 − α = 1/(1 + τ'), and for τ' ∈ (0, 1) \
                it is a scaled first-order predictor of x(k − τ'), which the reaching law then treats as the \
                    current state. What keeps the loop stable is the Bartoszewicz law's low gain near s = 0, \
                        not the compensation; the alternative rows show how each compensator changes the \
                            numbers.",
            stated_design: Some("design={method=\"dlqr\",q=[1000.0,1000.0],r=1.0}"),
        },
        Claim {
            id: "ch4 Table 4.1",
            source: "§4.4.2, Table 4.1, Figs. 4.19–4.20",
            statement: "At τ = 12.8 ms: conventional SMC unstable; switching DSMC stable, settling 1 s, \
                chattering within the band; non-switching DSMC stable, settling 0.3 s, negligible \
                    chattering.",
            config_name: "ch4_dc_motor_bartoszewicz.toml",
            config: ch4,
            cases: vec![
                case("conventional SMC", conventional(30.0, 2000.0)),
                case(
                    "switching DSMC",
                    sets(&["law={kind=\"gao\",q=30.0,epsilon=2000.0}"]),
                ),
                case("non-switching DSMC", vec![]),
            ],
            checks: vec![
                chk(0, UnstableWhile { stable: 2 }),
                base(1, Stable),
                chk(1, SettlesBy(1.0)),
                base(2, Stable),
                chk(2, SettlesBy(0.3)),
                chk(2, ChatterLessThan { than: 1 }),
            ],
            alternatives: vec![2],
            notes: "The non-switching law's far lower chattering reproduces clearly. Its settling time is \
                set by the sliding dynamics of the printed Cs (the invariant zero of (F, G, Cs)) and by the \
                    (3.33) actuator scaling: the alternative rows without actuator compensation settle \
                        faster. The conventional SMC fails our stability rule by the same Gao ripple as the \
                            switching DSMC ({ripple:0} % and {ripple:1} % of the step between the samples, \
                                Table 3.2's remark applies): its comparison check holds against the non-switching \
                                    law, but the switching DSMC's 'stable, settling 1 s' does not reproduce.",
            stated_design: Some("design={method=\"dlqr\",q=[1000.0,1000.0],r=1.0}"),
        },
        Claim {
            id: "ch4 Wu-Chen",
            source: "§4.4.1, Figs. 4.2–4.13",
            statement: "For the Wu–Chen example from x0 = [1, 1] with delays 3 ≤ τ ≤ 20 ms and ψ = 100, both \
                states converge to zero and s(k) stays within |s(k)| ≤ 0.2.",
            config_name: "ch4_wu_chen.toml",
            config: wu,
            cases: vec![case("τ ∈ [3, 20] ms", vec![])],
            checks: vec![chk(0, Stable), chk(0, SBandWithin(0.2))],
            alternatives: vec![0],
            notes: "",
            stated_design: Some("design={method=\"dlqr\",q=[1000.0,1000.0],r=1.0}"),
        },
        Claim {
            id: "ch4 TrueTime CAN",
            source: "§4.4.3, Figs. 4.21–4.36, Table 4.2",
            statement: "Over CAN (τ = 14.7 ms incl. processing) the non-switching DSMC tracks the reference \
                with settling 1 s and tolerates 10 % and 30 % packet loss; at 50 % loss the system goes \
                    unstable; the conventional SMC is unstable.",
            config_name: "ch4_truetime_can.toml",
            config: can,
            cases: truetime_cases(),
            checks: truetime_checks(),
            alternatives: vec![0],
            notes: "The thesis does not say which conventional SMC it ran here. The check uses the fair \
                comparison: the same non-switching law on the uncompensated surface Cs x(k − τ'), no \
                    actuator compensation. The Gao-type conventional SMC with the DC motor's q = 30, ε = \
                        2000 is shown too (no check): those gains are far too large for the Wu–Chen plant, \
                            so its divergence says nothing about delay compensation. With the (3.33) \
                                actuator term the steady input is scaled by 1 − α′ = 1/(1 + τ′ca), which a \
                                    tracking task with non-zero steady input (Wu–Chen, u_ref ≠ 0) must work \
                                        against: compare the settling time with and without actuator \
                                            compensation in the alternatives. Loss on the sensor link only \
                                                makes the law reuse the last sample; on this slow plant \
                                                    (poles −0.7, −1.5 s⁻¹) holding a sample for a period or \
                                                        two changes little, so we see no instability at 50 % \
                                                            loss; the text does not say what TrueTime's loss \
                                                                did beyond dropping frames.",
            stated_design: Some("design={method=\"dlqr\",q=[1000.0,1000.0],r=1.0}"),
        },
        Claim {
            id: "ch4 TrueTime Ethernet",
            source: "§4.4.3, Figs. 4.37–4.52, Table 4.2",
            statement: "Over switched Ethernet (τ = 27.5 ms incl. processing) the non-switching DSMC tracks \
                with settling 1 s and tolerates up to 30 % loss; 50 % loss is unstable; the conventional SMC \
                    is unstable.",
            config_name: "ch4_truetime_ethernet.toml",
            config: eth,
            cases: truetime_cases(),
            checks: truetime_checks(),
            alternatives: vec![0],
            notes: "Same remarks as for CAN; with τ′ca = 0.443 the (3.33) gain deficit 1 − α′ = 0.69 is \
                larger, and the settling time with thesis compensation grows accordingly.",
            stated_design: Some("design={method=\"dlqr\",q=[1000.0,1000.0],r=1.0}"),
        },
        Claim {
            id: "ch5 multirate",
            source: "§5.5, Figs. 5.2–5.18",
            statement: "The multirate output-feedback DSMC (Λ = 3) drives the Wu–Chen states from x0 = [0.5, \
                0.5] to zero for total delays 12.8 and 25.6 ms.",
            config_name: "ch5_multirate.toml",
            config: ch5,
            cases: vec![
                case("τ = 12.8 ms", vec![]),
                case("τ = 25.6 ms", tau_split(25.6)),
            ],
            checks: vec![chk(0, Stable), chk(1, Stable)],
            alternatives: vec![1],
            notes: "We take ζ = h/Λ = 10 ms (the thesis's ζ = 2 ms, φ = 6 ms contradict its own τ' = 0.426 \
                at h = 30 ms). The estimator (5.6) reconstructs x from the output stack and the input the \
                    law sent, but the (3.33) actuator applies u − α′u(k−1) instead, so the estimate is \
                        biased by an amount that grows with τca; compare the alternative rows at 25.6 ms \
                            without actuator compensation.",
            stated_design: Some("design={method=\"dlqr\",q=[1000.0,1000.0],r=1.0}"),
        },
        Claim {
            id: "ch6 random delay and loss",
            source: "§6.5.1, Figs. 6.2–6.20",
            statement: "With random total delay 3–55 ms (Poisson model, P(τ < h) = 0.63), x0 = [5, −5], ψ = \
                10: the DSMC is stable with |s(k)| ≤ 0.1 without loss, and with 10 % and 30 % Bernoulli \
                    packet loss; at 50 % loss the response is unacceptable (high-frequency oscillations).",
            config_name: "ch6_random_delay_loss.toml",
            config: ch6,
            cases: vec![
                case("no loss", loss_both(0.0, true)),
                case("10 % loss", loss_both(0.1, true)),
                case("30 % loss", vec![]),
                case("50 % loss", loss_both(0.5, true)),
            ],
            checks: vec![
                base(0, Stable),
                chk(0, SBandWithin(0.1)),
                chk(1, Stable),
                chk(2, Stable),
                chk(3, Unstable),
            ],
            alternatives: vec![0, 2],
            notes: "Under Assumption 4 a sample whose delay exceeds h is lost, so the delay model alone \
                loses 37 % of the periods' commands before any Bernoulli loss. At 30 % loss {stable:2} of the \
                    seeds are stable: judged on every state and s, the others end in oscillation (median |s| \
                        disturbance band {s_band:2}, tail |e| {ripple:2} % of the initial output). The surface \
                            (6.23) is a filter of x'c with root −ᾱ/(1 − ᾱ) (control::band): holding s in its \
                                band makes x'c(k+1) ≈ −ᾱ/(1 − ᾱ)·x'c(k), an alternating mode that is stable only \
                                    for ᾱ < 1/2 and decays slowly near it, which matches the thesis's \
                                        high-frequency oscillations at 50 %. At ᾱ = 0.5 the root is on the unit \
                                            circle and our law refuses to build, so the 50 % case runs with design \
                                                value ᾱ = 0.49 against a real loss of 50 %.",
            stated_design: Some("design={method=\"dlqr\",q=[1500.0,1000.0],r=1.0}"),
        },
        Claim {
            id: "ch6 reversed probabilities",
            source: "§6.5.1, Figs. 6.21–6.22",
            statement: "With the delay probabilities reversed (P(τ < h) = 0.37) the technique cannot \
                compensate the delay and the response becomes unstable with high-frequency oscillations.",
            config_name: "ch6_reversed_probability.toml",
            config: ch6r,
            cases: vec![
                case("P(τ < h) = 0.37, 30 % loss", vec![]),
                case("P(τ < h) = 0.37, no loss", loss_both(0.0, true)),
            ],
            checks: vec![chk(0, Unstable), chk(1, Unstable)],
            alternatives: vec![],
            notes: "The text attributes the failure to the reversed delay probabilities and does not say \
                which loss was active; we run it with the 30 % loss of the base case and without loss. Under \
                    Assumption 4, P(τ ≥ h) = 0.63 loses 63 % of the commands; the actuator holds, the plant \
                        is slow, and without packet loss {stable:1} of the seeds still converge (the check \
                            needs at most 20 %). With 30 % loss on top (76 % of commands lost) none does.",
            stated_design: Some("design={method=\"dlqr\",q=[1500.0,1000.0],r=1.0}"),
        },
        Claim {
            id: "ch7 multiple packet loss",
            source: "§7.5.1, Figs. 7.3–7.21",
            statement: "With the state sent as two packets, random delay 3–55 ms (P(τ < h) = 0.67) and x0 = \
                [5, −5], the DSMC converges with 10 % and 20 % multiple packet loss; at 30 % the delay is no \
                    longer compensated.",
            config_name: "ch7_multi_packet.toml",
            config: ch7,
            cases: vec![
                case("10 % loss", vec![]),
                case("20 % loss", loss_both(0.2, false)),
                case("30 % loss", loss_both(0.3, false)),
            ],
            checks: vec![base(0, Stable), chk(1, Stable), chk(2, Unstable)],
            alternatives: vec![],
            notes: "The thesis's 30 % statement ('not compensated') is read as failing our stability rule. \
                Each state packet is held separately when lost (7.3–7.6), so a 30 % per-packet loss still \
                    delivers most of the state each period; the |s| disturbance band grows with the loss \
                        ({s_band:0} at 10 %, {s_band:2} at 30 %) and bursts of losses throw s and the states \
                            out of their bands for a while, but every seed recovers: judged on all states and \
                                s over the last 10 % of the run, {stable:2} of the seeds are stable at 30 %.",
            stated_design: Some("design={method=\"dlqr\",q=[1000.0,1000.0],r=1.0}"),
        },
    ]
}
