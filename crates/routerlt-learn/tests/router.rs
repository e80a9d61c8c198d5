//! Stage-4 acceptance tests: the phase selector learns a label that depends on two window
//! positions, the stabilizer grid search respects its constraints, and multi-controller routing picks each
//! specialist in its phase.

use proptest::prelude::*;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use routerlt_core::{ControllerId, LatentWindow, Observation, PhaseSelector, SelectorInput, Stabilizer};
use routerlt_learn::router::grid::score_eta;
use routerlt_learn::router::{
    FitConfig, FitReport, GridConstraints, RouterTrainOptions, RoutingRow, RowSource, SelectorKind, Split,
    StabilizerGrid, Standardization, ValEpisode, WindowSpec, WindowedSplit, build_splits, fit_selector,
    load_router, select_eta, train_router,
};

/// A binary selector fitted on the CPU device, without progress output.
fn fit_binary(
    train: &WindowedSplit,
    val: &WindowedSplit,
    st: &Standardization,
    cfg: &FitConfig,
) -> (routerlt_learn::router::LearnedSelector, FitReport) {
    fit_selector(train, val, st, SelectorKind::Binary, cfg, &routerlt_learn::default_device(), &mut |_| {}).unwrap()
}

fn normal(rng: &mut ChaCha8Rng) -> f32 {
    StandardNormal.sample(rng)
}

/// Episodes of i.i.d. latents with per-dimension offset and scale (so standardization matters); the label at
/// step t is 1 iff z_t[0] > 0.3 and z_{t−Δ}[1] > 0.3 (in standardized units) — a function of both window
/// positions that neither position alone determines.
fn two_position_rows(
    episodes: usize,
    steps: usize,
    d_z: usize,
    stride: usize,
    seed: u64,
    split: Split,
    ep0: u64,
) -> Vec<RoutingRow> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut rows = Vec::new();
    for e in 0..episodes {
        let zs: Vec<Vec<f32>> = (0..steps)
            .map(|_| (0..d_z).map(|i| 3.0 + i as f32 + (1.0 + i as f32) * normal(&mut rng)).collect())
            .collect();
        let unit = |z: &[f32], i: usize| (z[i] - 3.0 - i as f32) / (1.0 + i as f32);
        for t in 0..steps {
            let old = t.saturating_sub(stride);
            let label = u8::from(unit(&zs[t], 0) > 0.3 && unit(&zs[old], 1) > 0.3);
            rows.push(RoutingRow {
                episode: ep0 + e as u64,
                t: t as u64,
                z: zs[t].clone(),
                label,
                privileged_phase: None,
                split,
                source: RowSource::Privileged,
            });
        }
    }
    rows
}

#[test]
fn selector_learns_a_label_of_two_window_positions() {
    let (d_z, stride) = (8, 2);
    let spec = WindowSpec { w: 2, stride, delta_r: 1 };
    let mut rows = two_position_rows(40, 50, d_z, stride, 1, Split::Train, 0);
    rows.extend(two_position_rows(10, 50, d_z, stride, 2, Split::Val, 100));
    let splits = build_splits(&rows, spec, d_z, 2).unwrap();
    let st = Standardization::fit(&splits.train_latents, d_z).unwrap();
    let cfg = FitConfig { epochs: 60, batch_size: 128, lr: 3e-3, patience: 15, seed: 7, ..FitConfig::default() };
    let (_, report) = fit_binary(&splits.train, &splits.val, &st, &cfg);
    assert!(report.best_val_auprc >= 0.95, "val AUPRC {} (epochs {:?})", report.best_val_auprc, report.epochs);

    // The same data with the old window member removed cannot be learned: the test depends on the window.
    let spec1 = WindowSpec { w: 1, stride, delta_r: 1 };
    let s1 = build_splits(&rows, spec1, d_z, 2).unwrap();
    let (_, r1) = fit_binary(&s1.train, &s1.val, &st, &cfg);
    assert!(r1.best_val_auprc < 0.8, "a W = 1 selector should not see z_(t−Δ): AUPRC {}", r1.best_val_auprc);
}

#[test]
fn fitting_is_bitwise_deterministic() {
    let (d_z, stride) = (4, 2);
    let spec = WindowSpec { w: 2, stride, delta_r: 1 };
    let mut rows = two_position_rows(6, 30, d_z, stride, 3, Split::Train, 0);
    rows.extend(two_position_rows(3, 30, d_z, stride, 4, Split::Val, 50));
    let splits = build_splits(&rows, spec, d_z, 2).unwrap();
    let st = Standardization::fit(&splits.train_latents, d_z).unwrap();
    let cfg = FitConfig { epochs: 3, batch_size: 32, seed: 11, ..FitConfig::default() };
    let (a, ra) = fit_binary(&splits.train, &splits.val, &st, &cfg);
    let (b, rb) = fit_binary(&splits.train, &splits.val, &st, &cfg);
    assert_eq!(a.weights(), b.weights());
    assert_eq!(ra, rb);
}

/// Three privileged phases cycle VLA → π_1 → VLA → π_2 → VLA; z_t is a noisy code of the current phase plus a
/// drift, so the selector must read the latent, and the phase is visible one window member late at most.
fn three_phase_episode(rng: &mut ChaCha8Rng, d_z: usize) -> (Vec<Vec<f32>>, Vec<u8>) {
    let lens =
        [rng.random_range(8..14), rng.random_range(10..16), rng.random_range(6..10), rng.random_range(10..16), 6];
    let owners = [0u8, 1, 0, 2, 0];
    let mut zs = Vec::new();
    let mut labels = Vec::new();
    for (seg, (&len, &owner)) in lens.iter().zip(&owners).enumerate() {
        for _ in 0..len {
            let z: Vec<f32> = (0..d_z)
                .map(|i| {
                    let code = if i == owner as usize { 2.0 } else { 0.0 };
                    let progress = if i == 3 { seg as f32 } else { 0.0 };
                    code + progress + 0.35 * normal(rng)
                })
                .collect();
            zs.push(z);
            labels.push(owner);
        }
    }
    (zs, labels)
}

#[test]
fn multi_controller_routing_picks_each_specialist_in_its_phase() {
    let d_z = 6;
    let mut rng = ChaCha8Rng::seed_from_u64(21);
    let mut rows = Vec::new();
    for e in 0..40u64 {
        let (zs, labels) = three_phase_episode(&mut rng, d_z);
        let split = if e < 30 { Split::Train } else { Split::Val };
        for (t, (z, l)) in zs.into_iter().zip(labels).enumerate() {
            let source = RowSource::Privileged;
            rows.push(RoutingRow { episode: e, t: t as u64, z, label: l, privileged_phase: None, split, source });
        }
    }
    let opts = RouterTrainOptions {
        window: WindowSpec { w: 2, stride: 2, delta_r: 1 },
        fit: FitConfig { epochs: 40, batch_size: 64, lr: 3e-3, patience: 10, seed: 5, ..FitConfig::default() },
        grid: StabilizerGrid {
            tau_enter: vec![0.5, 0.7],
            tau_exit: vec![0.3, 0.5],
            d_enter: vec![1, 2],
            d_exit: vec![1, 2],
            d_occ: vec![0, 3],
        },
        constraints: GridConstraints::default(),
        critical_phases: vec!["pickup".into(), "insertion".into()],
    };
    let trained = train_router(&rows, d_z, 3, &opts, &routerlt_learn::default_device(), &mut |_| {}).unwrap();
    assert!(trained.fit.best_val_auprc > 0.9, "macro AUPRC {}", trained.fit.best_val_auprc);
    assert!(trained.grid.feasible, "{:?}", trained.grid.chosen);

    // Save, reload, and route fresh episodes through core's LatentWindow + Stabilizer, as the runtime does.
    let dir = tempfile::tempdir().unwrap();
    trained.save(&dir.path().join("router")).unwrap();
    let (cfg, mut sel) = load_router(&dir.path().join("router")).unwrap();
    assert_eq!(sel.num_controllers(), 3);
    let obs = Observation::default();
    for _ in 0..5 {
        let (zs, labels) = three_phase_episode(&mut rng, d_z);
        let mut window = LatentWindow::new(cfg.w, cfg.stride, cfg.delta_r, d_z).unwrap();
        let mut stab = Stabilizer::new(cfg.eta, 2).unwrap();
        let mut p = [0.0f32; 3];
        let mut ctl = Vec::new();
        for z in &zs {
            window.push(z);
            let input =
                SelectorInput { window: window.as_slice(), w: cfg.w, d_z, observation: &obs, privileged: None };
            sel.posterior(&input, &mut p);
            ctl.push(stab.decide(&p).controller());
        }
        for k in 1..=2u8 {
            let in_phase: Vec<usize> = (0..labels.len()).filter(|&t| labels[t] == k).collect();
            let held = in_phase.iter().filter(|&&t| ctl[t] == ControllerId(k)).count();
            assert!(
                held * 4 >= in_phase.len() * 3,
                "π{k} held {held} of {} steps: {ctl:?} vs {labels:?}",
                in_phase.len()
            );
            let outside_phase = (0..labels.len()).filter(|&t| ctl[t] == ControllerId(k) && labels[t] != k).count();
            assert!(outside_phase <= 3, "π{k} held {outside_phase} steps outside its phase: {ctl:?} vs {labels:?}");
        }
    }
}

fn arb_episode() -> impl Strategy<Value = ValEpisode> {
    (3usize..12, 2usize..8, 3usize..12, prop::collection::vec(0.0f32..1.0, 40)).prop_map(|(a, b, c, noise)| {
        let labels: Vec<ControllerId> = (0..a + b + c)
            .map(|t| if t >= a && t < a + b { ControllerId(1) } else { ControllerId::GENERALIST })
            .collect();
        let posteriors = labels
            .iter()
            .enumerate()
            .flat_map(|(t, l)| {
                // Informative but noisy: the true label shifts the posterior up by 0.4.
                let p = (0.6 * noise[t % noise.len()] + if l.is_generalist() { 0.0 } else { 0.4 }).min(1.0);
                [1.0 - p, p]
            })
            .collect();
        ValEpisode { decision_steps: (0..labels.len()).collect(), labels, posteriors }
    })
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 48, ..ProptestConfig::default() })]

    /// When some η of the grid is feasible, the chosen η is feasible and no feasible η has a higher J_val (or the
    /// same J_val with fewer switches); when none is, the selection says so.
    #[test]
    fn grid_search_never_returns_a_violating_eta_when_a_feasible_one_exists(
        episodes in prop::collection::vec(arb_episode(), 1..5),
        floor in prop::sample::select(vec![0.5f64, 0.8, 1.0]),
        ceiling in prop::sample::select(vec![0.0f64, 0.1, 0.5]),
    ) {
        let grid = StabilizerGrid {
            tau_enter: vec![0.4, 0.6, 0.8],
            tau_exit: vec![0.2, 0.4, 0.6],
            d_enter: vec![1, 2, 3],
            d_exit: vec![1, 2],
            d_occ: vec![0, 2],
        };
        let c = GridConstraints { entry_recall_floor: floor, false_entries_ceiling: ceiling, tolerance: 1 };
        let sel = select_eta(&episodes, 2, &grid, &c).unwrap();
        let all: Vec<_> = grid.candidates().unwrap().into_iter().map(|eta| score_eta(&episodes, eta, 2, &c).unwrap()).collect();
        let any_feasible = all.iter().any(|r| r.entry_recall >= floor && r.false_entries_per_episode <= ceiling);
        prop_assert_eq!(sel.feasible, any_feasible);
        if any_feasible {
            prop_assert!(sel.chosen.entry_recall >= floor && sel.chosen.false_entries_per_episode <= ceiling);
            for r in all.iter().filter(|r| r.feasible) {
                prop_assert!(
                    r.j_val < sel.chosen.j_val
                        || (r.j_val == sel.chosen.j_val && r.switches_per_episode >= sel.chosen.switches_per_episode),
                    "feasible {:?} beats chosen {:?}", r, sel.chosen
                );
            }
            prop_assert!(sel.relaxation.is_none());
        } else {
            prop_assert!(sel.relaxation.is_some());
        }
        // The chosen η's reported scores are reproducible by scoring it alone.
        prop_assert_eq!(score_eta(&episodes, sel.chosen.eta, 2, &c).unwrap(), sel.chosen);
    }
}
