//! `report.json` (DESIGN §5: raw counts first, everything else derivable) and `report.md` (tables beside the
//! paper's numbers, clearly labelled as the paper's).

use super::evaluate::{
    EpisodeRecord, MethodEval, SpecialistRouting, failure_phases, final_phases, routing_analysis, stage_names,
};
use super::method::Method;
use routerlt_core::ProvenanceReport;
use routerlt_core::metrics::{self, MeanStd, RoutingSummary};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::fmt::Write as _;

/// One method at one training seed.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct MethodReport {
    /// DESIGN §5 method name.
    pub method: String,
    /// Where the episodes ran: `embedded:<task>` (the embedded benchmark) or the remote env's name
    /// (`libero:libero_object`; a remote env whose name has no `kind:` prefix is `remote:<name>`). An entry is
    /// keyed by (method, seed, env): an evaluation replaces only the entry of its own env. Entries written before
    /// the field existed read as the embedded env of their report's task ([`Report::parse`]).
    #[serde(default)]
    pub env: String,
    /// Training seed of the stack this method ran on.
    pub seed: u64,
    /// Evaluated episodes.
    pub episodes: u64,
    /// Full-task successes.
    pub successes: u64,
    /// Episodes reaching each stage.
    pub stage_successes: BTreeMap<String, u64>,
    /// Executed env steps over all episodes.
    pub total_steps: u64,
    /// Derived rates: success, each stage, successes_per_1000, conversion (cable).
    pub rates: BTreeMap<String, f64>,
    /// Wilson 95 % intervals of success and each stage.
    pub wilson95: BTreeMap<String, [f64; 2]>,
    /// Routing analysis per specialist.
    pub routing: Vec<SpecialistRouting>,
    /// Provenance audit of the method's traces.
    pub provenance: ProvenanceSummary,
    /// Failed episodes by the phase they failed in: the furthest privileged phase each reached.
    pub failures_by_phase: BTreeMap<String, u64>,
    /// Failed episodes by the privileged phase of their last step.
    #[serde(default)]
    pub failures_by_final_phase: BTreeMap<String, u64>,
    /// Episode reset seeds, in evaluation order (identical across methods).
    pub episode_seeds: Vec<u64>,
    /// Mean switches per episode.
    pub switches_per_episode: f64,
    /// Fault steps over all episodes (clamped actions included).
    pub fault_steps: u64,
    /// Steps per fault kind over all episodes (`clamped`, `bad_proposal`, `bad_specialist_chunk`, `hold`,
    /// `encode_failed`, `nonfinite_posterior`).
    #[serde(default)]
    pub faults: BTreeMap<String, u64>,
    /// Steps with a fault other than `clamped` (a clamp is expected where a regression head meets a ±1 action
    /// space; the others mean a component misbehaved).
    #[serde(default)]
    pub real_fault_steps: u64,
    /// Episodes restarted from their reset on another env endpoint after theirs failed mid-episode (`eval --env
    /// libero:H1:P1,H2:P2`); the episodes counted above are the complete reruns. Absent when none was.
    #[serde(default, skip_serializing_if = "crate::pipeline::is_default")]
    pub retries: u64,
    /// The env endpoints lost during the evaluation, with their errors. Absent when none was.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub lost_endpoints: Vec<String>,
    /// Isolated evaluations: how the episodes started — `replay` (the generalist's own rollout replayed to its
    /// recorded phase entry, live state handed over), `offset` (arm at rest at a recorded TCP offset),
    /// `standardized` (the env's standardized entry state). Absent for full episodes and in entries evaluated
    /// before the field existed (those are offset-mode on pick-place).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub entry_mode: Option<String>,
}

/// DESIGN §5 provenance block.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct ProvenanceSummary {
    /// Episodes audited.
    pub episodes_checked: u64,
    /// Violations found (0 is the only acceptable value).
    pub violations: u64,
    /// The first few violations, for debugging.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub examples: Vec<String>,
}

impl From<&ProvenanceReport> for ProvenanceSummary {
    fn from(p: &ProvenanceReport) -> Self {
        Self {
            episodes_checked: p.episodes_checked,
            violations: p.violations.len() as u64,
            examples: p.violations.iter().take(5).cloned().collect(),
        }
    }
}

/// The whole `report.json`.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Report {
    /// Task name.
    pub task: String,
    /// Profile (`demo`, `default`, `tiny`).
    pub profile: String,
    /// Protocol (cable-insertion: operator-aligned / autonomous).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub protocol: Option<String>,
    /// One entry per method and seed.
    pub methods: Vec<MethodReport>,
    /// Isolated evaluations from standardized phase-entry states (cable-insertion).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub isolated: Vec<MethodReport>,
    /// Methods that could not be evaluated, with the reason (e.g. no router: no critical-phase labels).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub skipped: Vec<Skipped>,
    /// The routing analysis of each routed method over the episodes of every training seed together (a report of
    /// several seeds; absent in a single seed's).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub pooled_routing: Vec<PooledRouting>,
}

/// One method's routing analysis over the held-out episodes of all its training seeds together: counts are
/// summed and the median entry delay is the median over the pooled covered intervals, not a mean of the seeds'
/// medians ([`pool_routing`]).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct PooledRouting {
    /// DESIGN §5 method name, as its entries spell it.
    pub method: String,
    /// Where the pooled episodes ran ([`MethodReport::env`]).
    pub env: String,
    /// The training seeds pooled.
    pub seeds: Vec<u64>,
    /// Episodes over those seeds.
    pub episodes: u64,
    /// Full-task successes over those seeds.
    pub successes: u64,
    /// Mean switches per episode over the pooled episodes.
    pub switches_per_episode: f64,
    /// Routing analysis per specialist over the pooled episodes.
    pub routing: Vec<SpecialistRouting>,
}

/// The env key of the embedded benchmark's `task` ([`MethodReport::env`]).
pub fn embedded_env(task: &str) -> String {
    format!("embedded:{task}")
}

/// The env key of a remote env named `name` in its spec ([`MethodReport::env`]): LIBERO's server names its envs
/// `libero:<suite>`; a name without a `kind:` prefix (the embedded benchmark served by `routerlt serve env`) gets
/// `remote:`, so it never shares a key with the embedded env itself.
pub fn remote_env(name: &str) -> String {
    if name.contains(':') { name.to_string() } else { format!("remote:{name}") }
}

impl Report {
    /// Parse `report.json` text; an entry without `env` (written before entries were keyed by env) is given the
    /// embedded env of the report's task.
    pub fn parse(text: &str) -> serde_json::Result<Self> {
        let mut r: Self = serde_json::from_str(text)?;
        let default = embedded_env(&r.task);
        for m in r.methods.iter_mut().chain(&mut r.isolated).filter(|m| m.env.is_empty()) {
            m.env.clone_from(&default);
        }
        Ok(r)
    }

    /// The report restricted to the entries of `env` (`methods` and `isolated`; `skipped` is kept).
    pub fn of_env(&self, env: &str) -> Self {
        let keep = |v: &[MethodReport]| v.iter().filter(|m| m.env == env).cloned().collect();
        Self { methods: keep(&self.methods), isolated: keep(&self.isolated), ..self.clone() }
    }

    /// The envs of this report's entries other than `env`, in first-appearance order.
    pub fn other_envs(&self, env: &str) -> Vec<String> {
        let mut out: Vec<String> = Vec::new();
        for m in self.methods.iter().chain(&self.isolated) {
            if m.env != env && !out.contains(&m.env) {
                out.push(m.env.clone());
            }
        }
        out
    }
}

/// A method that could not be evaluated at one seed.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Skipped {
    /// Method name.
    pub method: String,
    /// Training seed.
    pub seed: u64,
    /// Why.
    pub reason: String,
}

/// Build a method report from its evaluation.
pub fn method_report(
    task: &str,
    method: &str,
    seed: u64,
    critical_phases: &[String],
    eval: &MethodEval,
    tolerance: usize,
) -> MethodReport {
    let eps = &eval.episodes;
    let n = eps.len() as u64;
    let successes = eps.iter().filter(|e| e.stages.success).count() as u64;
    let total_steps = eps.iter().map(|e| e.steps).sum();
    let mut r = MethodReport {
        method: method.to_string(),
        seed,
        episodes: n,
        successes,
        total_steps,
        routing: routing_analysis(eps, critical_phases, tolerance),
        provenance: (&eval.provenance).into(),
        failures_by_phase: failure_phases(eps),
        failures_by_final_phase: final_phases(eps),
        episode_seeds: eps.iter().map(|e| e.seed).collect(),
        switches_per_episode: if n == 0 {
            0.0
        } else {
            eps.iter().map(|e| e.switches as f64).sum::<f64>() / n as f64
        },
        fault_steps: eps.iter().map(|e| e.fault_steps as u64).sum(),
        faults: eps.iter().flat_map(|e| &e.faults).fold(BTreeMap::new(), |mut m, (k, v)| {
            *m.entry(k.clone()).or_default() += u64::from(*v);
            m
        }),
        real_fault_steps: eps.iter().map(|e| u64::from(e.real_fault_steps)).sum(),
        retries: eval.retries,
        lost_endpoints: eval.lost_endpoints.clone(),
        ..Default::default()
    };
    let mut put = |name: &str, k: u64| {
        r.rates.insert(name.to_string(), metrics::rate(k, n));
        if let Some((lo, hi)) = metrics::wilson95(k, n) {
            r.wilson95.insert(name.to_string(), [lo, hi]);
        }
    };
    put("success", successes);
    for (name, f) in stage_names(task) {
        let k = eps.iter().filter(|e| f(&e.stages)).count() as u64;
        put(name, k);
        r.stage_successes.insert(name.to_string(), k);
    }
    r.rates.insert("successes_per_1000".into(), metrics::successes_per_1000(successes, total_steps));
    if let (Some(&fix), Some(&ins)) = (r.stage_successes.get("fixture"), r.stage_successes.get("insertion")) {
        r.rates.insert("conversion".into(), metrics::rate(ins, fix));
    }
    r
}

/// Clamped actions apart from real faults, per method (summed over seeds): a reader sees whether anything went
/// wrong, rather than a fault count dominated by routine clamping.
pub fn faults_markdown(reports: &[MethodReport]) -> String {
    let mut s = String::from(
        "| Method | steps | clamped steps (%) | real fault steps | real faults by kind |\n|---|---|---|---|---|\n",
    );
    for m in method_names(reports) {
        let rs: Vec<&MethodReport> = reports.iter().filter(|r| r.method == m).collect();
        if rs.iter().any(|r| r.faults.is_empty() && r.fault_steps > 0) {
            // An entry evaluated before faults were counted by kind (cached in report.json): only the total is
            // known, so claiming "none" would be false.
            let total: u64 = rs.iter().map(|r| r.fault_steps).sum();
            let _ = writeln!(
                s,
                "| {m} | {} | not recorded by kind ({total} fault steps in all) | – | – |",
                rs.iter().map(|r| r.total_steps).sum::<u64>()
            );
            continue;
        }
        let steps: u64 = rs.iter().map(|r| r.total_steps).sum();
        let clamped: u64 = rs.iter().map(|r| r.faults.get("clamped").copied().unwrap_or(0)).sum();
        let real: u64 = rs.iter().map(|r| r.real_fault_steps).sum();
        let mut kinds: BTreeMap<&str, u64> = BTreeMap::new();
        for (k, v) in rs.iter().flat_map(|r| &r.faults).filter(|(k, _)| k.as_str() != "clamped") {
            *kinds.entry(k).or_default() += v;
        }
        let kinds = if kinds.is_empty() {
            "none".to_string()
        } else {
            kinds.iter().map(|(k, v)| format!("{k} {v}")).collect::<Vec<_>>().join(", ")
        };
        let _ = writeln!(
            s,
            "| {m} | {steps} | {clamped} ({:.1}) | {real} | {kinds} |",
            100.0 * metrics::rate(clamped, steps)
        );
    }
    s
}

/// The paper's Table II (LIBERO-Object, SmolVLA), for side-by-side display: (full-task, pickup, per 1k steps).
pub fn paper_table2(method: &str) -> Option<(&'static str, &'static str, &'static str)> {
    Some(match method {
        "vla@5" => ("82.50 ± 5.90", "90.00 ± 0.00", "4.65 ± 0.47"),
        "vla@10" => ("85.00 ± 0.00", "85.00 ± 0.00", "4.97 ± 0.03"),
        "oracle-self-route" => ("83.33 ± 0.00", "83.33 ± 0.00", "4.80 ± 0.00"),
        "oracle-rlt" => ("91.11 ± 0.96", "92.22 ± 0.96", "5.56 ± 0.09"),
        "routerlt" => ("92.22 ± 2.55", "92.78 ± 1.92", "5.68 ± 0.24"),
        "routerlt-image-only" => ("90.56 ± 1.93", "92.22 ± 0.96", "5.48 ± 0.17"),
        "full-trajectory-rl" => ("88.89 ± 1.92", "90.56 ± 0.96", "5.37 ± 0.13"),
        _ => return None,
    })
}

/// The paper's real-robot figures (Trossen, SmolVLA): (fixture %, insertion %, trials).
pub fn paper_trossen(method: &str) -> Option<(&'static str, &'static str, &'static str)> {
    if method.contains("-entry-") {
        return None; // isolated evaluations: the paper's figures are quoted under that table
    }
    Some(match method {
        m if m.starts_with("vla@") => ("53.3", "6.7", "30"),
        "oracle-rlt" => ("80.0", "33.3", "30"),
        "routerlt" => ("65.0", "35.0", "20"),
        _ => return None,
    })
}

fn fmt_ms(m: Option<MeanStd>, scale: f64) -> String {
    match m {
        Some(MeanStd { mean, std: Some(s), .. }) => format!("{:.2} ± {:.2}", mean * scale, s * scale),
        Some(MeanStd { mean, std: None, .. }) => format!("{:.2}", mean * scale),
        None => "–".into(),
    }
}

/// Methods in first-appearance order.
pub fn method_names(reports: &[MethodReport]) -> Vec<String> {
    let mut names: Vec<String> = Vec::new();
    for r in reports {
        if !names.contains(&r.method) {
            names.push(r.method.clone());
        }
    }
    names
}

/// How many training seeds `reports` hold.
pub fn seed_count(reports: &[MethodReport]) -> usize {
    reports.iter().map(|r| r.seed).collect::<std::collections::BTreeSet<_>>().len()
}

/// Mean ± sample std over seeds of one rate.
pub fn over_seeds(reports: &[MethodReport], method: &str, rate: &str) -> Option<MeanStd> {
    let xs: Vec<f64> =
        reports.iter().filter(|r| r.method == method).filter_map(|r| r.rates.get(rate).copied()).collect();
    metrics::mean_std(&xs)
}

/// The pick-place table (ours beside the paper's).
pub fn table2_markdown(reports: &[MethodReport]) -> String {
    let mut s = String::new();
    let seeds = seed_count(reports);
    let _ = writeln!(
        s,
        "| Method | Full-task success (%) | Pickup success (%) | Successes / 1k steps | paper: full-task | paper: pickup | paper: / 1k |"
    );
    let _ = writeln!(s, "|---|---|---|---|---|---|---|");
    for m in method_names(reports) {
        let label = m.parse::<super::method::Method>().map(|x| x.label()).unwrap_or_else(|_| m.clone());
        let (pf, pp, pk) = paper_table2(&m).unwrap_or(("–", "–", "–"));
        let _ = writeln!(
            s,
            "| {label} | {} | {} | {} | {pf} | {pp} | {pk} |",
            fmt_ms(over_seeds(reports, &m, "success"), 100.0),
            fmt_ms(over_seeds(reports, &m, "pickup"), 100.0),
            fmt_ms(over_seeds(reports, &m, "successes_per_1000"), 1.0),
        );
    }
    let _ = writeln!(
        s,
        "\nOurs: mean ± sample std over {seeds} training seed(s), embedded benchmark. Paper: LIBERO-Object with SmolVLA (Table II), quoted for comparison only."
    );
    s
}

/// Where the failures happen: failed episodes per method (summed over seeds) by the furthest privileged phase they
/// reached — the premise is that most VLA failures are pickup failures.
pub fn failures_markdown(reports: &[MethodReport]) -> String {
    let mut s = String::new();
    let _ =
        writeln!(s, "| Method | failed episodes | by the furthest phase reached | by the phase of the last step |");
    let _ = writeln!(s, "|---|---|---|---|");
    let fmt = |h: &BTreeMap<String, u64>| {
        if h.is_empty() {
            "–".to_string()
        } else {
            h.iter().map(|(k, n)| format!("{k} {n}")).collect::<Vec<_>>().join(", ")
        }
    };
    for m in method_names(reports) {
        let label = m.parse::<super::method::Method>().map(|x| x.label()).unwrap_or_else(|_| m.clone());
        let (mut furthest, mut last, mut failed) = (BTreeMap::new(), BTreeMap::new(), 0u64);
        for r in reports.iter().filter(|r| r.method == m) {
            failed += r.episodes.saturating_sub(r.successes);
            for (k, n) in &r.failures_by_phase {
                *furthest.entry(k.clone()).or_insert(0) += n;
            }
            for (k, n) in &r.failures_by_final_phase {
                *last.entry(k.clone()).or_insert(0) += n;
            }
        }
        let _ = writeln!(s, "| {label} | {failed} | {} | {} |", fmt(&furthest), fmt(&last));
    }
    s
}

/// The cable-insertion summary over training seeds: each stage's rate as mean ± sample std, one row per method, in
/// first-appearance order (the per-seed rows with their Wilson intervals are [`cable_markdown`]'s).
pub fn cable_over_seeds_markdown(reports: &[MethodReport]) -> String {
    let mut s = String::new();
    let seeds = seed_count(reports);
    let _ = writeln!(s, "| Method | Pickup (%) | Pickup→fixture (%) | Final insertion (%) | paper: insertion |");
    let _ = writeln!(s, "|---|---|---|---|---|");
    for m in method_names(reports) {
        let (_, pi, _) = paper_trossen(&m).unwrap_or(("–", "–", "–"));
        let _ = writeln!(
            s,
            "| {m} | {} | {} | {} | {pi} |",
            fmt_ms(over_seeds(reports, &m, "pickup"), 100.0),
            fmt_ms(over_seeds(reports, &m, "fixture"), 100.0),
            fmt_ms(over_seeds(reports, &m, "insertion"), 100.0),
        );
    }
    // The episodes behind each rate, as the rows hold them (a replayed isolated row has as many as its entries).
    let episodes: std::collections::BTreeSet<u64> = reports.iter().map(|r| r.episodes).collect();
    let per_row = episodes.iter().map(u64::to_string).collect::<Vec<_>>().join(" or ");
    let _ = writeln!(s, "\nOurs: mean ± sample std over {seeds} training seed(s), {per_row} episodes per seed.");
    s
}

/// The cable-insertion table with Wilson intervals (ours beside the paper's).
pub fn cable_markdown(reports: &[MethodReport]) -> String {
    let mut s = String::new();
    let _ = writeln!(
        s,
        "| Method | seed | trials | Pickup (%) [Wilson 95 %] | Pickup→fixture (%) [Wilson 95 %] | Final insertion (%) [Wilson 95 %] | Conversion (%) | paper: fixture | paper: insertion | paper: trials |"
    );
    let _ = writeln!(s, "|---|---|---|---|---|---|---|---|---|---|");
    for r in reports {
        let w = |k: &str| {
            let rate = r.rates.get(k).copied().unwrap_or(0.0) * 100.0;
            match r.wilson95.get(k) {
                Some([lo, hi]) => format!("{rate:.1} [{:.1}, {:.1}]", lo * 100.0, hi * 100.0),
                None => format!("{rate:.1}"),
            }
        };
        let (pf, pi, pt) = paper_trossen(&r.method).unwrap_or(("–", "–", "–"));
        let _ = writeln!(
            s,
            "| {} | {} | {} | {} | {} | {} | {:.1} | {pf} | {pi} | {pt} |",
            r.method,
            r.seed,
            r.episodes,
            w("pickup"),
            w("fixture"),
            w("insertion"),
            r.rates.get("conversion").copied().unwrap_or(0.0) * 100.0
        );
    }
    // Only a table that quotes the paper says where the quote is from (the isolated rows have no paper figure).
    if reports.iter().any(|r| paper_trossen(&r.method).is_some()) {
        let _ = writeln!(
            s,
            "\nPaper: real Trossen robot with SmolVLA, operator-aligned protocol, quoted for comparison only."
        );
    }
    s
}

/// Pick-place isolated evaluations (from recorded phase entries of the generalist, router bypassed): pickup
/// success with its Wilson interval per method and seed.
pub fn isolated_pick_place_markdown(reports: &[MethodReport]) -> String {
    let mut s =
        String::from("| Method | seed | entries | trials | Pickup (%) [Wilson 95 %] |\n|---|---|---|---|---|\n");
    for r in reports {
        let mode = match r.entry_mode.as_deref() {
            Some("replay") => "replayed VLA@10 handover",
            Some("offset") => "recorded offset, arm at rest",
            Some("standardized") => "standardized",
            Some(other) => other,
            None => "recorded offset, arm at rest (no mode recorded)",
        };
        let rate = r.rates.get("pickup").copied().unwrap_or(0.0) * 100.0;
        let w = match r.wilson95.get("pickup") {
            Some([lo, hi]) => format!("{rate:.1} [{:.1}, {:.1}]", lo * 100.0, hi * 100.0),
            None => format!("{rate:.1}"),
        };
        let _ = writeln!(s, "| {} | {} | {mode} | {} | {w} |", r.method, r.seed, r.episodes);
    }
    s
}

/// The paper's headline claims, checked on this run's numbers (means over seeds), saying where ours differ from
/// the paper's. Pick-place: RouteRLT ≥ oracle-routed RLT − 1 pp, ≥ VLA@10 + 5 pp, and the most successes per
/// 1,000 steps. Cable-insertion: RouteRLT's final insertion ≥ 3× VLA@10's (a 0 % vs 0 % tie does not count).
pub fn claims_markdown(reports: &[MethodReport], cable: bool) -> String {
    let mean = |m: &str, rate: &str| over_seeds(reports, m, rate).map(|x| x.mean * 100.0);
    let pct = |v: Option<f64>| v.map_or("not evaluated".to_string(), |v| format!("{v:.1} %"));
    let verdict = |ok: Option<bool>| match ok {
        Some(true) => "yes",
        Some(false) => "**no**",
        None => "–",
    };
    let mut rows: Vec<(String, String, &str)> = Vec::new();
    let route = mean("routerlt", if cable { "insertion" } else { "success" });
    let vla = mean("vla@10", if cable { "insertion" } else { "success" });
    if cable {
        let ok = route.zip(vla).map(|(r, v)| r > 0.0 && r >= 3.0 * v);
        rows.push((
            "RouteRLT final insertion ≥ 3× VLA@10 (paper: 35.0 vs 6.7 %)".into(),
            format!("RouteRLT {} vs VLA@10 {}", pct(route), pct(vla)),
            verdict(ok),
        ));
    } else {
        let oracle = mean("oracle-rlt", "success");
        rows.push((
            "RouteRLT ≥ oracle-routed RLT − 1 pp (paper: 92.2 vs 91.1 %)".into(),
            format!("RouteRLT {} vs oracle-routed RLT {}", pct(route), pct(oracle)),
            verdict(route.zip(oracle).map(|(r, o)| r >= o - 1.0)),
        ));
        rows.push((
            "RouteRLT ≥ VLA@10 + 5 pp (paper: 92.2 vs 85.0 %)".into(),
            format!("RouteRLT {} vs VLA@10 {}", pct(route), pct(vla)),
            verdict(route.zip(vla).map(|(r, v)| r >= v + 5.0)),
        ));
        let per_k = |m: &str| over_seeds(reports, m, "successes_per_1000").map(|x| x.mean);
        let best = method_names(reports)
            .into_iter()
            .filter_map(|m| per_k(&m).map(|v| (m, v)))
            .max_by(|a, b| a.1.total_cmp(&b.1));
        let ours = per_k("routerlt");
        rows.push((
            "RouteRLT has the most successes per 1,000 steps (paper: 5.68)".into(),
            match (&best, ours) {
                (Some((m, v)), Some(o)) => {
                    let label = m.parse::<super::method::Method>().map(|x| x.label()).unwrap_or_else(|_| m.clone());
                    format!("RouteRLT {o:.2}; highest {label} {v:.2}")
                }
                _ => "RouteRLT not evaluated".into(),
            },
            verdict(best.zip(ours).map(|((_, v), o)| o >= v)),
        ));
    }
    let mut s = String::from("| The paper's claim | This run | Holds? |\n|---|---|---|\n");
    for (claim, ours, ok) in rows {
        let _ = writeln!(s, "| {claim} | {ours} | {ok} |");
    }
    s
}

/// One specialist's routing cells, from the specialist column to "failed, phase never completed".
fn routing_cells(sr: &SpecialistRouting, switches_per_episode: f64) -> String {
    let rec = |x: Option<f64>| x.map_or("–".into(), |v| format!("{v:.3}"));
    format!(
        "π{} ({}) | {} / {} (k = {}) | {} | {switches_per_episode:.2} | {} ({} episodes) | {} ({} episodes) | {}",
        sr.controller.0,
        sr.phase,
        rec(sr.strict.entry_recall),
        rec(sr.near_boundary.entry_recall),
        sr.tolerance,
        sr.near_boundary.median_entry_delay.map_or("–".into(), |d| format!("{d:.1}")),
        sr.strict.false_entries,
        sr.strict.episodes_with_false_entry,
        sr.near_boundary.false_entries,
        sr.near_boundary.episodes_with_false_entry,
        sr.never_completed,
    )
}

const ROUTING_COLUMNS: &str = "specialist | entry recall (strict / k) | median entry delay (steps) | switches / \
                               episode | false entries strict | false entries near-boundary | failed, phase never \
                               completed";

/// Routing-analysis table.
pub fn routing_markdown(reports: &[MethodReport]) -> String {
    let mut s = String::new();
    let _ = writeln!(s, "| Method | seed | {ROUTING_COLUMNS} |");
    let _ = writeln!(s, "|---|---|---|---|---|---|---|---|---|");
    for r in reports {
        for sr in &r.routing {
            let _ = writeln!(s, "| {} | {} | {} |", r.method, r.seed, routing_cells(sr, r.switches_per_episode));
        }
    }
    s
}

/// Whether two routing summaries hold the same numbers: the counts and the median exactly, the per-episode
/// means to 1e-9 (a report read back from JSON need not hold their last bit).
fn same_routing(a: &RoutingSummary, b: &RoutingSummary) -> bool {
    let counts = |s: &RoutingSummary| {
        (
            s.episodes,
            s.target_intervals,
            s.covered,
            s.false_entries,
            s.episodes_with_false_entry,
            s.median_entry_delay,
        )
    };
    counts(a) == counts(b) && (a.switches_per_episode - b.switches_per_episode).abs() <= 1e-9
}

/// Pool one method's entries over training seeds: `entries` pairs each seed's entry with its evaluated episodes
/// (c_t and ȳ_t per step, e.g. read back from the seed's trace), and the pooled analysis is [`routing_analysis`]
/// over all of them together. Each seed's episodes must reproduce its entry's routing numbers first, so a trace
/// rewritten by a later evaluation is refused rather than pooled.
pub fn pool_routing(entries: &[(&MethodReport, Vec<EpisodeRecord>)]) -> anyhow::Result<PooledRouting> {
    let Some((first, _)) = entries.first() else { anyhow::bail!("no entries to pool") };
    let critical: Vec<String> = first.routing.iter().map(|r| r.phase.clone()).collect();
    let tolerance = first.routing.first().map_or(0, |r| r.tolerance);
    for (entry, eps) in entries {
        let again = routing_analysis(eps, &critical, tolerance);
        let same = eps.len() as u64 == entry.episodes
            && again.len() == entry.routing.len()
            && again.iter().zip(&entry.routing).all(|(a, b)| {
                (a.controller, &a.phase, a.tolerance) == (b.controller, &b.phase, b.tolerance)
                    && same_routing(&a.strict, &b.strict)
                    && same_routing(&a.near_boundary, &b.near_boundary)
            });
        if !same {
            anyhow::bail!(
                "{} seed {}: its {} traced episodes do not reproduce the entry's {} episodes and routing numbers",
                entry.method,
                entry.seed,
                eps.len(),
                entry.episodes
            );
        }
    }
    let all: Vec<EpisodeRecord> = entries.iter().flat_map(|(_, eps)| eps.iter().cloned()).collect();
    let mut routing = routing_analysis(&all, &critical, tolerance);
    for (k, sr) in routing.iter_mut().enumerate() {
        // A count of episodes pools as a sum; the stage flags it reads are in the entries, not in the traces.
        sr.never_completed = entries.iter().map(|(e, _)| e.routing[k].never_completed).sum();
    }
    let episodes: u64 = entries.iter().map(|(e, _)| e.episodes).sum();
    let switches: f64 = entries.iter().map(|(e, _)| e.switches_per_episode * e.episodes as f64).sum();
    Ok(PooledRouting {
        method: first.method.clone(),
        env: first.env.clone(),
        seeds: entries.iter().map(|(e, _)| e.seed).collect(),
        episodes,
        successes: entries.iter().map(|(e, _)| e.successes).sum(),
        switches_per_episode: if episodes == 0 { 0.0 } else { switches / episodes as f64 },
        routing,
    })
}

/// The routing table pooled over seeds ([`pool_routing`]), with the methods that could not be pooled and why,
/// then [`relabel_check_markdown`].
pub fn pooled_routing_markdown(
    pooled: &[PooledRouting],
    not_pooled: &[(String, String)],
    delta_r: usize,
) -> String {
    let mut s = String::from(
        "\nPooled over seeds: every seed's episodes together (counts summed; the median over the pooled covered \
         intervals).\n\n",
    );
    let _ = writeln!(
        s,
        "| Method | seeds | episodes | {ROUTING_COLUMNS} | strict false entries / episode | full task (%) |"
    );
    let _ = writeln!(s, "|---|---|---|---|---|---|---|---|---|---|---|---|");
    for p in pooled {
        let seeds = p.seeds.iter().map(u64::to_string).collect::<Vec<_>>().join(", ");
        for sr in &p.routing {
            let _ = writeln!(
                s,
                "| {} | {seeds} | {} | {} | {:.3} | {:.1} |",
                p.method,
                p.episodes,
                routing_cells(sr, p.switches_per_episode),
                sr.strict.false_entries_per_episode,
                100.0 * metrics::rate(p.successes, p.episodes)
            );
        }
    }
    for (method, why) in not_pooled {
        let _ = writeln!(s, "\n**Not pooled: {method}** — {why}");
    }
    s.push_str(&relabel_check_markdown(pooled, delta_r));
    s
}

/// Issue 22's targets for the relabelled router, on the pooled numbers of `routerlt` and `routerlt-relabel` (empty
/// unless both are pooled), per specialist: strict false entries per episode at most half the privileged router's,
/// strict entry recall ≥ 0.98, median entry delay (the table's, at k) ≤ 1 decision (Δ_r steps), and full-task
/// success not lower.
pub fn relabel_check_markdown(pooled: &[PooledRouting], delta_r: usize) -> String {
    let find = |m: Method| pooled.iter().find(|p| p.method == m.to_string());
    let (Some(base), Some(relabel)) = (find(Method::RouterLt), find(Method::RouterLtRelabel)) else {
        return String::new();
    };
    let verdict = |ok: bool| if ok { "pass" } else { "**fail**" };
    let list = |p: &PooledRouting| p.seeds.iter().map(u64::to_string).collect::<Vec<_>>().join(", ");
    let seeds = if base.seeds == relabel.seeds {
        list(relabel)
    } else {
        format!("{}; routerlt over seeds {}", list(relabel), list(base))
    };
    let mut s = String::new();
    let full = |p: &PooledRouting| 100.0 * metrics::rate(p.successes, p.episodes);
    // Rates compared as cross-multiplied counts, so that exactly half (or an equal rate) is not lost to rounding.
    let (ne_b, ne_r) = (base.episodes as u128, relabel.episodes as u128);
    let full_ok = u128::from(relabel.successes) * ne_b >= u128::from(base.successes) * ne_r;
    for (b, r) in base.routing.iter().zip(&relabel.routing) {
        let (fb, fr) = (b.strict.false_entries_per_episode, r.strict.false_entries_per_episode);
        let change =
            if fb > 0.0 { format!("{:+.0} %", 100.0 * (fr / fb - 1.0)).replace('-', "−") } else { "–".into() };
        let false_ok = 2 * r.strict.false_entries as u128 * ne_b <= b.strict.false_entries as u128 * ne_r;
        let recall_ok = r.strict.entry_recall.is_some_and(|x| x >= 0.98);
        let delay = r.near_boundary.median_entry_delay;
        let delay_ok = delay.is_some_and(|d| d <= delta_r as f64);
        let all = false_ok && recall_ok && delay_ok && full_ok;
        let _ = writeln!(
            s,
            "\n**Relabel vs privileged router** (issue 22, pooled over seeds {seeds}), π{} ({}): strict false entries \
             / episode {fr:.3} vs {fb:.3} ({change}; at most half: {}); strict entry recall {} (≥ 0.98: {}); median \
             entry delay {}, Δ_r = {delta_r} (≤ 1 decision: {}); full task {:.1} vs {:.1} % (not lower: {}). \
             {}",
            r.controller.0,
            r.phase,
            verdict(false_ok),
            r.strict.entry_recall.map_or("–".into(), |x| format!("{x:.3}")),
            verdict(recall_ok),
            delay.map_or("–".into(), |d| format!("{d:.1} steps")),
            verdict(delay_ok),
            full(relabel),
            full(base),
            verdict(full_ok),
            if all { "All four hold." } else { "**Not all four hold.**" }
        );
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pipeline::evaluate::EpisodeRecord;
    use routerlt_core::{ControllerId, StageFlags};

    #[test]
    fn clamped_actions_are_told_apart_from_real_faults() {
        let ep = |faults: &[(&str, u32)], real: u32| EpisodeRecord {
            steps: 100,
            faults: faults.iter().map(|(k, v)| (k.to_string(), *v)).collect(),
            real_fault_steps: real,
            ..Default::default()
        };
        let eval = MethodEval {
            episodes: vec![ep(&[("clamped", 40)], 0), ep(&[("clamped", 10), ("bad_proposal", 2), ("hold", 1)], 2)],
            ..Default::default()
        };
        let r = method_report("pick-place", "vla@10", 0, &["pickup".into()], &eval, 2);
        assert_eq!(
            (r.faults["clamped"], r.faults["bad_proposal"], r.faults["hold"], r.real_fault_steps),
            (50, 2, 1, 2)
        );
        let md = faults_markdown(&[r]);
        assert!(md.contains("| vla@10 | 200 | 50 (25.0) | 2 | bad_proposal 2, hold 1 |"), "{md}");
        let clean = method_report("pick-place", "vla@5", 0, &[], &MethodEval::default(), 2);
        assert!(faults_markdown(&[clean]).contains("| vla@5 | 0 | 0 (0.0) | 0 | none |"));
        // An entry from before per-kind counts says so instead of claiming no faults.
        let old =
            MethodReport { method: "vla@10".into(), total_steps: 900, fault_steps: 400, ..Default::default() };
        assert!(
            faults_markdown(&[old]).contains("| vla@10 | 900 | not recorded by kind (400 fault steps in all) |")
        );
    }

    #[test]
    fn the_cable_summary_is_the_mean_and_sample_std_over_seeds_of_each_stage() {
        let row = |seed: u64, ins: f64| MethodReport {
            method: "oracle-rlt".into(),
            seed,
            episodes: 60,
            rates: [("pickup", 0.8), ("fixture", 0.6), ("insertion", ins)]
                .into_iter()
                .map(|(k, v)| (k.to_string(), v))
                .collect(),
            ..MethodReport::default()
        };
        let md = cable_over_seeds_markdown(&[row(0, 0.1), row(1, 0.2), row(2, 0.3)]);
        // Insertion 10, 20, 30 %: mean 20, sample std 10; the paper's oracle-RLT insertion beside it.
        assert!(md.contains("| oracle-rlt | 80.00 ± 0.00 | 60.00 ± 0.00 | 20.00 ± 10.00 | 33.3 |"), "{md}");
        assert!(md.contains("over 3 training seed(s), 60 episodes per seed"), "the rows' own counts: {md}");
        // The per-seed table quotes the paper's source only where a row has a paper figure.
        let trossen = "Paper: real Trossen robot";
        assert!(cable_markdown(&[row(0, 0.1)]).contains(trossen));
        let isolated = MethodReport { method: "oracle-rlt-entry-pickup".into(), ..row(0, 0.1) };
        assert!(!cable_markdown(&[isolated]).contains(trossen), "no paper column, no footnote");
    }

    #[test]
    fn the_isolated_pickup_table_says_how_its_episodes_started() {
        let row = |method: &str, mode: Option<&str>| MethodReport {
            method: method.into(),
            episodes: 60,
            rates: BTreeMap::from([("pickup".to_string(), 0.9)]),
            wilson95: BTreeMap::from([("pickup".to_string(), [0.8, 0.95])]),
            entry_mode: mode.map(String::from),
            ..Default::default()
        };
        let md = isolated_pick_place_markdown(&[
            row("oracle-rlt-entry-pickup", Some("replay")),
            row("vla@10-entry-pickup", Some("offset")),
            row("vla@10-entry-pickup", None),
        ]);
        let lines: Vec<&str> = md.lines().collect();
        assert!(lines[0].contains("| entries |"), "{md}");
        assert!(lines[2].contains("replayed VLA@10 handover") && lines[2].contains("90.0 [80.0, 95.0]"), "{md}");
        assert!(lines[3].contains("recorded offset, arm at rest |"), "{md}");
        assert!(lines[4].contains("(no mode recorded)"), "{md}");
        // The mode round-trips through report.json, and an entry without it still parses.
        let json = serde_json::to_string(&row("x", Some("replay"))).unwrap();
        assert!(json.contains("\"entry_mode\":\"replay\""), "{json}");
        let back: MethodReport = serde_json::from_str(&serde_json::to_string(&row("x", None)).unwrap()).unwrap();
        assert_eq!(back.entry_mode, None);
    }

    #[test]
    fn counts_add_up() {
        let ep = |success: bool, picked: bool, steps: u64| EpisodeRecord {
            seed: steps,
            steps,
            stages: StageFlags { picked, success, ..Default::default() },
            controllers: vec![ControllerId(0); steps as usize],
            labels: vec![ControllerId(0); steps as usize],
            ..Default::default()
        };
        let eval = MethodEval {
            episodes: vec![ep(true, true, 100), ep(false, true, 300), ep(false, false, 300)],
            ..Default::default()
        };
        let r = method_report("pick-place", "vla@10", 0, &["pickup".into()], &eval, 2);
        assert_eq!((r.episodes, r.successes, r.total_steps), (3, 1, 700));
        assert_eq!(r.stage_successes["pickup"], 2);
        assert!((r.rates["successes_per_1000"] - 1000.0 / 700.0).abs() < 1e-12);
        assert_eq!(r.routing[0].never_completed, 1);
        assert_eq!(r.failures_by_phase.values().sum::<u64>(), 2);
        let md = table2_markdown(std::slice::from_ref(&r));
        assert!(md.contains("VLA@10") && md.contains("33.33"));
        assert!(failures_markdown(&[r]).contains("| VLA@10 | 2 |"));
    }

    #[test]
    fn the_papers_claims_are_checked_against_this_runs_numbers() {
        let r = |method: &str, success: f64, per_k: f64, insertion: f64| MethodReport {
            method: method.into(),
            rates: [("success", success), ("successes_per_1000", per_k), ("insertion", insertion)]
                .into_iter()
                .map(|(k, v)| (k.to_string(), v))
                .collect(),
            ..Default::default()
        };
        let pick =
            [r("vla@10", 0.233, 0.97, 0.0), r("oracle-rlt", 0.217, 0.85, 0.0), r("routerlt", 0.15, 0.56, 0.0)];
        let md = claims_markdown(&pick, false);
        assert_eq!(md.matches("**no**").count(), 3, "{md}");
        assert!(md.contains("RouteRLT 15.0 % vs oracle-routed RLT 21.7 %") && md.contains("highest VLA@10 0.97"));
        let good = [r("vla@10", 0.80, 4.0, 0.0), r("oracle-rlt", 0.90, 5.0, 0.0), r("routerlt", 0.895, 5.5, 0.0)];
        assert_eq!(claims_markdown(&good, false).matches("| yes |").count(), 3);
        let tie = [r("vla@10", 0.0, 0.0, 0.0), r("routerlt", 0.0, 0.0, 0.0)];
        assert!(claims_markdown(&tie, true).contains("**no**"), "0 % vs 0 % does not show a 3× gain");
        let cable = [r("vla@10", 0.0, 0.0, 0.067), r("routerlt", 0.0, 0.0, 0.35)];
        assert!(claims_markdown(&cable, true).contains("| yes |"));
        assert!(claims_markdown(&pick[..1], false).contains("not evaluated"));
    }

    #[test]
    fn routing_pooled_over_seeds_takes_the_median_of_all_episodes_and_checks_the_relabel_targets() {
        // One pickup interval at steps 2..=4; the specialist enters `delay` steps after its start, and re-enters
        // outside it at step 8 when `false_entry`.
        let ep = |delay: usize, false_entry: bool, success: bool| {
            let labels: Vec<ControllerId> = (0..10).map(|t| ControllerId(u8::from((2..=4).contains(&t)))).collect();
            let controllers = (0..10)
                .map(|t| ControllerId(u8::from((2 + delay..=4).contains(&t) || (false_entry && t == 8))))
                .collect();
            EpisodeRecord {
                steps: 10,
                stages: StageFlags { picked: true, success, ..Default::default() },
                controllers,
                labels,
                ..Default::default()
            }
        };
        let entry = |method: &str, seed: u64, eps: &[EpisodeRecord]| {
            let eval = MethodEval { episodes: eps.to_vec(), ..Default::default() };
            method_report("pick-place", method, seed, &["pickup".into()], &eval, 2)
        };
        let pool = |method: &str, seeds: [&[EpisodeRecord]; 2]| {
            let entries = [entry(method, 0, seeds[0]), entry(method, 1, seeds[1])];
            let pairs: Vec<_> = entries.iter().zip(seeds).map(|(e, eps)| (e, eps.to_vec())).collect();
            (pool_routing(&pairs).unwrap(), entries)
        };
        // Seed 0: three entries on time (median 0); seed 1: three of four 2 steps late (median 2). The mean of the
        // seeds' medians is 1; the median of the seven pooled delays (0, 0, 0, 0, 2, 2, 2) is 0.
        let seed0 = [ep(0, true, true), ep(0, false, true), ep(0, true, false)];
        let seed1 = [ep(2, true, true), ep(2, false, true), ep(2, true, true), ep(0, false, true)];
        let (base, entries) = pool("routerlt", [&seed0, &seed1]);
        let medians: Vec<f64> =
            entries.iter().map(|e| e.routing[0].near_boundary.median_entry_delay.unwrap()).collect();
        assert_eq!(medians, [0.0, 2.0]);
        let sr = &base.routing[0];
        assert_eq!(sr.near_boundary.median_entry_delay, Some(0.0));
        assert_eq!((base.seeds.clone(), base.episodes, base.successes), (vec![0, 1], 7, 6));
        assert_eq!((sr.strict.false_entries, sr.strict.target_intervals, sr.strict.covered), (4, 7, 7));
        assert!((sr.strict.false_entries_per_episode - 4.0 / 7.0).abs() < 1e-12);
        assert_eq!(sr.never_completed, entries.iter().map(|e| e.routing[0].never_completed).sum::<u64>());
        // A seed's episodes that are not its entry's (a trace rewritten by another evaluation) are refused.
        let swapped = [(&entries[0], seed1.to_vec()), (&entries[1], seed1.to_vec())];
        let err = pool_routing(&swapped).unwrap_err().to_string();
        assert!(err.contains("routerlt seed 0"), "{err}");

        // Without both routers there is nothing to compare; single seed reports never call this.
        assert_eq!(relabel_check_markdown(std::slice::from_ref(&base), 1), "");
        // One false entry in 7 episodes (−75 %), every interval covered, a median delay of 1 step, as many
        // successes: every target holds.
        let on_time = [ep(1, false, true), ep(1, false, true), ep(1, false, false)];
        let one_false = [ep(1, true, true), ep(1, false, true), ep(1, false, true), ep(1, false, true)];
        let (relabel, _) = pool("routerlt-relabel", [&on_time, &one_false]);
        let md = pooled_routing_markdown(&[base.clone(), relabel.clone()], &[], 1);
        assert!(md.contains("| routerlt | 0, 1 | 7 | π1 (pickup) | 1.000 / 1.000 (k = 2) | 0.0 |"), "{md}");
        assert!(md.contains("| 0.571 | 85.7 |"), "{md}");
        assert!(md.contains("strict false entries / episode 0.143 vs 0.571 (−75 %; at most half: pass)"), "{md}");
        assert!(md.contains("strict entry recall 1.000 (≥ 0.98: pass)"), "{md}");
        assert!(md.contains("median entry delay 1.0 steps, Δ_r = 1 (≤ 1 decision: pass)"), "{md}");
        assert!(md.contains("full task 85.7 vs 85.7 % (not lower: pass). All four hold."), "{md}");
        // Exactly half the false entries is at most half.
        let two_false = [ep(1, true, true), ep(1, false, true), ep(1, false, false)];
        let (half, _) = pool("routerlt-relabel", [&two_false, &one_false]);
        let md = relabel_check_markdown(&[base.clone(), half], 1);
        assert!(md.contains("0.286 vs 0.571 (−50 %; at most half: pass)"), "{md}");
        // One success fewer and a delay of 2 steps: those two fail, and the line says not all hold.
        let late0 = [ep(2, false, true), ep(2, false, true), ep(2, false, false)];
        let late1 = [ep(2, false, true), ep(2, false, true), ep(2, false, true), ep(0, false, false)];
        let (worse, _) = pool("routerlt-relabel", [&late0, &late1]);
        let md = relabel_check_markdown(&[base, worse], 1);
        assert!(md.contains("at most half: pass") && md.contains("≥ 0.98: pass"), "{md}");
        assert!(md.contains("median entry delay 2.0 steps, Δ_r = 1 (≤ 1 decision: **fail**)"), "{md}");
        assert!(md.contains("full task 71.4 vs 85.7 % (not lower: **fail**). **Not all four hold.**"), "{md}");
    }

    #[test]
    fn a_missed_grasp_that_rises_again_is_a_pickup_failure() {
        let ep = |furthest: &str, last: &str| EpisodeRecord {
            steps: 300,
            furthest_phase: Some(furthest.into()),
            final_phase: Some(last.into()),
            ..Default::default()
        };
        let eval = MethodEval {
            episodes: vec![ep("pickup", "approach"), ep("approach", "approach"), ep("transport", "pickup")],
            ..Default::default()
        };
        let r = method_report("pick-place", "vla@10", 0, &["pickup".into()], &eval, 2);
        let h = |v: &[(&str, u64)]| v.iter().map(|(k, n)| (k.to_string(), *n)).collect::<BTreeMap<_, _>>();
        assert_eq!(r.failures_by_phase, h(&[("approach", 1), ("pickup", 1), ("transport", 1)]));
        assert_eq!(r.failures_by_final_phase, h(&[("approach", 2), ("pickup", 1)]));
    }
}
