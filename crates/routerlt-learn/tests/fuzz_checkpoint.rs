//! Fuzzing the safetensors checkpoint loader on stable Rust: `checkpoint::load` + `checkpoint::load_module` on a
//! small burn module, and `router::load_router` (the deploy-time router, shapes checked against config.json), with
//! `model.safetensors` mutated — its JSON header structurally (a dtype, shape or data offset replaced by an edge
//! value; the 8-byte length prefix recomputed, or not) and the whole file byte by byte (header and payload).
//! A third test mutates a real (tiny) generalist's config.json the same way, with size edge values (0, 8192,
//! 2³², u64::MAX, 1e39, …): the model is built as a lazy skeleton and checked against the bounds and the weights
//! before anything config-sized is allocated, so no value aborts on allocation. Every case must load or return an
//! error, never panic or abort. Case counts are in the test names; proptest reports (and shrinks) any
//! input that panics.

use burn::module::Module;
use burn::nn::{Linear, LinearConfig};
use proptest::prelude::*;
use rand::SeedableRng;
use routerlt_core::StabilizerParams;
use routerlt_fuzz::{Op3, mutate_bytes, mutate_value};
use routerlt_learn::checkpoint::{self, WEIGHTS_FILE};
use routerlt_learn::router::{
    LearnedSelector, RouterConfig, SelectorNet, Standardization, load_router, save_router,
};
use serde::{Deserialize, Serialize};
use serde_json::Value;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

#[derive(Module, Debug)]
struct Tiny {
    a: Linear,
    b: Linear,
}

#[derive(Serialize, Deserialize, Debug, PartialEq)]
#[serde(deny_unknown_fields)]
struct TinyCfg {
    width: usize,
}

fn tiny(width: usize) -> Tiny {
    let device = routerlt_learn::default_device();
    Tiny {
        a: LinearConfig::new(3, width).init(&device),
        b: LinearConfig::new(width, 2).with_bias(false).init(&device),
    }
}

/// The pristine checkpoints, written once per test binary: `tiny/` (a burn module) and `router/`.
fn pristine() -> &'static (tempfile::TempDir, PathBuf, PathBuf) {
    static DIR: OnceLock<(tempfile::TempDir, PathBuf, PathBuf)> = OnceLock::new();
    DIR.get_or_init(|| {
        let d = tempfile::tempdir().unwrap();
        let tiny_dir = d.path().join("tiny");
        checkpoint::save(&tiny_dir, "tiny", &TinyCfg { width: 4 }, &checkpoint::module_to_tensors(&tiny(4)), &[])
            .unwrap();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let w = SelectorNet::init(3, 2, 4, 1, &mut rng);
        let st = Standardization { mean: vec![0.1, 0.2, 0.3], std: vec![1.0, 2.0, 3.0] };
        let cfg = RouterConfig {
            w: 2,
            stride: 10,
            delta_r: 5,
            d_z: 3,
            hidden: 4,
            controllers: 2,
            standardization: st.clone(),
            eta: StabilizerParams::default(),
            critical_phases: vec!["pickup".into()],
        };
        let router_dir = d.path().join("router");
        save_router(&router_dir, &cfg, &LearnedSelector::new(w, st).unwrap(), &[]).unwrap();
        (d, tiny_dir, router_dir)
    })
}

/// Load `dir` as what it is; `Err` is fine, a panic fails the test.
fn load(dir: &Path, router: bool) -> Result<(), String> {
    if router {
        return load_router(dir).map(drop).map_err(|e| e.to_string());
    }
    let ck = checkpoint::load::<TinyCfg>(dir, "tiny").map_err(|e| e.to_string())?;
    checkpoint::load_module(tiny(ck.config.width), &ck.tensors, &ck.weights_path)
        .map(drop)
        .map_err(|e| e.to_string())
}

/// A private copy of one pristine checkpoint, with `model.safetensors` replaced by `weights`.
fn with_weights(router: bool, weights: &[u8]) -> (tempfile::TempDir, PathBuf) {
    let (_, tiny_dir, router_dir) = pristine();
    let from = if router { router_dir } else { tiny_dir };
    let d = tempfile::tempdir().unwrap();
    let dir = d.path().join("ck");
    std::fs::create_dir(&dir).unwrap();
    std::fs::copy(from.join("config.json"), dir.join("config.json")).unwrap();
    std::fs::write(dir.join(WEIGHTS_FILE), weights).unwrap();
    (d, dir)
}

fn pristine_weights(router: bool) -> Vec<u8> {
    let (_, tiny_dir, router_dir) = pristine();
    std::fs::read((if router { router_dir } else { tiny_dir }).join(WEIGHTS_FILE)).unwrap()
}

/// `(header JSON, payload)` of a safetensors file.
fn split(bytes: &[u8]) -> (Value, Vec<u8>) {
    let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    (serde_json::from_slice(&bytes[8..8 + n]).unwrap(), bytes[8 + n..].to_vec())
}

/// Edge values a header value is replaced by (dtypes, shapes, offsets, names).
fn edge_values() -> Vec<Value> {
    serde_json::from_str(
        r#"[null, true, 0, -1, 1, 3, 4, 12, 4294967296, 18446744073709551615, 1e39, 0.5, "", "F32", "F64", "F16",
            "BF16", "I64", "U8", "BOOL", "F8_E4M3", "x", [], [0], [1], [3, 4], [4, 3], [2, 4], [4], [4, 4], [0, 0],
            [18446744073709551615, 2], [4294967296, 4294967296], [18446744073709551615], [0, 18446744073709551615],
            [48, 0], [0, 48], [0, 1000000], [3, 2], {}, {"dtype": "F32", "shape": [1], "data_offsets": [0, 4]}]"#,
    )
    .unwrap()
}

/// Tensor names op 3 renames a header key to.
const NAMES: [&str; 7] = ["a.weight", "a.bias", "b.weight", "proj.weight", "head.bias", "__metadata__", ""];

/// A tiny generalist checkpoint (1 training step on 2 frames), written once per test binary.
fn pristine_vla() -> &'static (tempfile::TempDir, PathBuf) {
    use routerlt_learn::tokenizer::Tokenizer;
    use routerlt_learn::vla::{
        ActionHead, DemoEpisode, DemoFrame, DemoSet, Profile, VlaTrainConfig, config_for, profile_sizes, train_vla,
    };
    static DIR: OnceLock<(tempfile::TempDir, PathBuf)> = OnceLock::new();
    DIR.get_or_init(|| {
        let size = profile_sizes(Profile::Tiny).0;
        let mut demos = DemoSet::new(vec!["agentview".into(), "wrist".into()], size, 2, 2);
        let frame = |v: f32| DemoFrame {
            images: vec![vec![(v * 200.0) as u8; size * size * 3]; 2],
            state: vec![v, -v],
            action: vec![v, 1.0 - v],
        };
        demos.push(DemoEpisode { task: "pick it".into(), frames: vec![frame(0.2), frame(0.8)] }).unwrap();
        let tok = Tokenizer::build(demos.tasks(), None);
        let cfg = config_for(&demos, &tok, Profile::Tiny, ActionHead::Regression, 4);
        let tc = VlaTrainConfig { steps: 1, batch_size: 2, lr: 1e-3, seed: 0, grad_shards: 1 };
        let t = train_vla(cfg, tok, &demos, None, &tc, &routerlt_learn::default_device(), |_, _| {}).unwrap();
        let d = tempfile::tempdir().unwrap();
        let dir = d.path().join("vla");
        t.vla.save(&dir).unwrap();
        (d, dir)
    })
}

/// Edge values a config.json value is replaced by: sizes at and far beyond the bounds, and wrong types.
fn config_edge_values() -> Vec<Value> {
    serde_json::from_str(
        r#"[null, true, 0, -1, 1, 2, 3, 7, 64, 8192, 8193, 40000, 100000000, 4294967296, 18446744073709551615,
            1e39, 0.5, "", "x", [], [0], [1e39], ["agentview"], {}]"#,
    )
    .unwrap()
}

/// Little-endian u64 edge values a byte edit may write over eight bytes (the header length, an offset).
fn edge_words() -> Vec<Vec<u8>> {
    [0u64, 1, 7, u32::MAX as u64, 1 << 40, u64::MAX].map(|w| w.to_le_bytes().to_vec()).to_vec()
}

#[test]
fn the_unmutated_checkpoints_load() {
    for router in [false, true] {
        let (_d, dir) = with_weights(router, &pristine_weights(router));
        assert_eq!(load(&dir, router), Ok(()), "router: {router}");
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 256, ..ProptestConfig::default() })]

    /// 256 cases: one to four structural mutations of the safetensors header, its length prefix recomputed (or,
    /// one case in four, left as it was).
    #[test]
    fn fuzz_checkpoint_header_mutations_never_panic_256_cases(
        router in any::<bool>(),
        keep_length in 0u8..4,
        edits in prop::collection::vec((any::<usize>(), any::<u8>(), any::<usize>()), 1..5),
    ) {
        let original = pristine_weights(router);
        let (mut header, payload) = split(&original);
        for (target, op, pick) in edits {
            mutate_value(&mut header, target, op, pick, &edge_values(), Op3::Rename(&NAMES));
        }
        let json = header.to_string().into_bytes();
        let len =
            if keep_length == 0 { original[..8].to_vec() } else { (json.len() as u64).to_le_bytes().to_vec() };
        let bytes = [len, json, payload].concat();
        let (_d, dir) = with_weights(router, &bytes);
        let _ = load(&dir, router);
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 256, ..ProptestConfig::default() })]

    /// 256 cases: one to eight byte edits of model.safetensors, half of them in the header.
    #[test]
    fn fuzz_checkpoint_byte_mutations_never_panic_256_cases(
        router in any::<bool>(),
        edits in prop::collection::vec((any::<usize>(), any::<u8>(), any::<u8>()), 1..9),
    ) {
        let mut bytes = pristine_weights(router);
        let header_end = 8 + u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
        // Even positions fall in the header (the 8-byte length and the JSON), odd ones anywhere.
        let at = |pos: usize, n: usize| {
            if pos.is_multiple_of(2) { (pos / 2) % n.min(header_end.max(1)) } else { (pos / 2) % n }
        };
        mutate_bytes(&mut bytes, &edits, at, &edge_words());
        let (_d, dir) = with_weights(router, &bytes);
        let _ = load(&dir, router);
    }
}

#[test]
fn the_unmutated_generalist_loads() {
    routerlt_learn::vla::Vla::load(&pristine_vla().1, &routerlt_learn::default_device()).unwrap();
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 256, ..ProptestConfig::default() })]

    /// 256 cases: one to four structural mutations of a generalist's config.json (sizes, layout, normalization).
    #[test]
    fn fuzz_generalist_config_mutations_never_panic_or_abort_256_cases(
        edits in prop::collection::vec((any::<usize>(), any::<u8>(), any::<usize>()), 1..5),
    ) {
        let from = &pristine_vla().1;
        let mut config: Value =
            serde_json::from_slice(&std::fs::read(from.join("config.json")).unwrap()).unwrap();
        for (target, op, pick) in edits {
            mutate_value(&mut config, target, op, pick, &config_edge_values(), Op3::Scale(&[0.0, 2.0, 1e3, 1e9]));
        }
        let d = tempfile::tempdir().unwrap();
        let dir = d.path().join("vla");
        std::fs::create_dir(&dir).unwrap();
        for f in std::fs::read_dir(from).unwrap() {
            let f = f.unwrap();
            std::fs::copy(f.path(), dir.join(f.file_name())).unwrap();
        }
        std::fs::write(dir.join("config.json"), config.to_string()).unwrap();
        let _ = routerlt_learn::vla::Vla::load(&dir, &routerlt_learn::default_device());
    }
}
