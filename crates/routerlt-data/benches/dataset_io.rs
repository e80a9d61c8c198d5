//! Frames/s written and read (decoded) for 64×64 two-camera episodes.
//!
//! `cargo bench -p routerlt-data --bench dataset_io`. Images are synthetic but scene-like (smooth shading, flat
//! objects, mild sensor noise) so PNG sizes and speeds are close to the embedded renderer's; pure noise would
//! be incompressible and understate throughput.

use divan::counter::ItemsCount;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use routerlt_core::{ControllerId, Image, Observation};
use routerlt_data::Existing;
use routerlt_data::lerobot::{DatasetConfig, DatasetWriter, FrameRecord, LeRobotDataset};
use routerlt_data::loader::BcLoader;
use std::path::Path;

const SIZE: u32 = 64;
const FRAMES: usize = 200;

fn main() {
    divan::main();
}

fn config() -> DatasetConfig {
    DatasetConfig {
        fps: 20,
        robot_type: None,
        state_dim: 8,
        state_names: None,
        action_dim: 7,
        action_names: None,
        cameras: vec![(SIZE, SIZE), (SIZE, SIZE)],
        phase_names: vec![],
        phase_map: vec![],
        data_files_size_in_mb: 100.0,
        chunks_size: 1000,
    }
}

fn scene(rng: &mut ChaCha8Rng, t: usize, name: &str) -> Image {
    let mut rgb = Vec::with_capacity((SIZE * SIZE * 3) as usize);
    let (ox, oy) = (10 + (t % 40) as u32, 20 + (t % 25) as u32);
    for y in 0..SIZE {
        for x in 0..SIZE {
            let inside = x >= ox && x < ox + 12 && y >= oy && y < oy + 12;
            let base = if inside { [200u8, 40, 30] } else { [90 + (y as u8), 80 + (x as u8) / 2, 70] };
            for c in base {
                rgb.push(c.saturating_add(rng.random_range(0..3)));
            }
        }
    }
    Image { name: name.into(), width: SIZE, height: SIZE, rgb }
}

fn observations() -> Vec<Observation> {
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    (0..FRAMES)
        .map(|t| Observation {
            t: t as u64,
            images: vec![scene(&mut rng, t, "agentview"), scene(&mut rng, t + 7, "wrist")],
            proprio: vec![0.1; 8],
            instruction: "pick up the butter and place it in the basket".into(),
        })
        .collect()
}

fn write(root: &Path, obs: &[Observation]) {
    let mut w = DatasetWriter::create(root, config(), Existing::Replace).unwrap();
    let action = [0.0f32; 7];
    for (t, o) in obs.iter().enumerate() {
        w.add_frame(&FrameRecord {
            observation: o,
            action: &action,
            reward: 0.0,
            done: t + 1 == obs.len(),
            privileged_phase: Some(0),
            controller: ControllerId::GENERALIST,
        })
        .unwrap();
    }
    w.end_episode(true).unwrap();
    w.finish().unwrap();
}

/// Encode 200 frames (2 × PNG each), write parquet + metadata, commit atomically.
#[divan::bench(sample_count = 10)]
fn write_frames(b: divan::Bencher) {
    let obs = observations();
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("ds");
    b.counter(ItemsCount::new(FRAMES)).bench_local(|| write(&root, &obs));
}

/// Open the dataset, read all rows and decode every PNG into the training cache.
#[divan::bench(sample_count = 10)]
fn read_decode_frames(b: divan::Bencher) {
    let obs = observations();
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("ds");
    write(&root, &obs);
    b.counter(ItemsCount::new(FRAMES)).bench_local(|| {
        let ds = LeRobotDataset::open(&root).unwrap();
        BcLoader::new(&ds, None, 10).unwrap()
    });
}
