//! The budgets of a reproduction (`routerlt reproduce --profile NAME|FILE`), as a typed serde configuration.
//!
//! The named profiles (`tiny`, `demo`, `default`) are built in code, not shipped as JSON files: the measurement
//! that justifies each number sits as a comment beside it, which JSON cannot hold, and `demo` and `tiny` are
//! written as their differences from `default`, so what each one changes is visible and a new field gets the
//! paper's budget everywhere unless a profile says otherwise. `routerlt reproduce --print-profile NAME` prints
//! a named profile as JSON; an edited copy runs with `--profile FILE`, after [`Profile::check`] accepted it.

use crate::pipeline::train::vla::ProfileArg;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// Budgets of a reproduction. Its JSON form is a profile file: every field is required and an unknown field is
/// refused, so a typo never silently falls back to a default.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Profile {
    /// Profile name: in the report, and in the default run directory `runs/<task>-<name>`.
    pub name: String,
    /// Expert demonstrations for BC.
    pub demo_episodes: usize,
    /// σ of the Gaussian demonstration noise on pick-place.
    pub demo_noise: f32,
    /// DART demonstrations (noisy execution, clean labels).
    pub dart: bool,
    /// Pick-place demonstrations, specialist practice and routing labels cycle through the evaluated items
    /// ([`PICK_PLACE_EVAL_ITEMS`](crate::pipeline::components::PICK_PLACE_EVAL_ITEMS)), as LIBERO trains and
    /// tests a suite on the same tasks; `false`: the env's choice among all ten items per seed.
    pub train_on_eval_items: bool,
    /// σ on cable-insertion: the 1 mm port tolerates far less white action noise (σ 0.05 already fails every
    /// expert episode), so the demonstrations there are cleaner.
    pub cable_demo_noise: f32,
    /// Generalist size preset (`tiny` | `default`, as `train vla --profile`).
    #[serde(with = "flag_value")]
    pub vla_profile: ProfileArg,
    /// Generalist gradient steps (null: the size preset's default).
    pub vla_steps: Option<usize>,
    /// Generalist peak learning rate.
    pub vla_lr: f64,
    /// Actions per action-expert query of the generalist (`train vla --actions-per-query`); divides H.
    pub vla_actions_per_query: usize,
    /// Hidden width of the generalist's keypoint stem (`train vla --keypoint-hidden`).
    pub vla_keypoint_hidden: usize,
    /// ReLU in the keypoint stem instead of GELU (`train vla --keypoint-activation`).
    pub vla_keypoint_relu: bool,
    /// Gradient shards per step of the generalist and the encoder, one thread each (`--grad-shards`).
    pub grad_shards: usize,
    /// DAgger rounds after behaviour cloning (pick-place; 0: plain BC).
    pub vla_dagger_rounds: usize,
    /// Expert-labelled generalist rollouts per DAgger round.
    pub vla_dagger_episodes: usize,
    /// Fine-tuning steps per DAgger round.
    pub vla_dagger_steps: usize,
    /// Encoder gradient steps.
    pub encoder_steps: usize,
    /// Online episodes per specialist.
    pub specialist_episodes: usize,
    /// Validate each specialist every N online updates (0: after the offline fit and at the end only).
    pub specialist_eval_every: u64,
    /// Validation episodes per point (training-validation seeds); the deployed actor is the best point.
    pub specialist_eval_episodes: u32,
    /// Demonstrations whose phase windows join each specialist's offline buffer (0: warm-up rollouts only).
    pub specialist_demo_episodes: usize,
    /// Offline critic updates per specialist before online fine-tuning.
    pub specialist_offline_updates: u32,
    /// Hidden width of the specialists' actor and critics.
    pub specialist_hidden: usize,
    /// Specialist mini-batch size.
    pub specialist_batch: usize,
    /// Routing-label episodes.
    pub routing_episodes: usize,
    /// Every K-th routing episode starts from the pickup entry state (0: none; see `collect routing
    /// --entry-every`).
    pub routing_entry_every: usize,
    /// Router epochs.
    pub router_epochs: usize,
    /// Relabel rounds of the `routerlt-relabel` router (`train router --relabel-rounds`; 0: no such row).
    pub relabel_rounds: u32,
    /// Deployed-RouteRLT rollouts per relabel round (0: as many as the routing episodes).
    pub relabel_episodes: usize,
    /// Near-boundary tolerance k (steps) of the relabelled router's η constraints. The privileged router keeps
    /// the paper's k (the protocol's, 2): its labels put the boundary where the oracle does, so an entry a step
    /// early is label noise. The relabel labels come from the states the deployed policy actually reached, and
    /// what relabelling is for is to remove the false entries that policy makes — which are counted strictly, so
    /// its grid counts them strictly too (0).
    pub relabel_tolerance: usize,
    /// Held-out evaluation episodes.
    pub eval_episodes: usize,
    /// Whether to run the image-only ablation (a second encoder, specialist and router).
    pub image_only: bool,
    /// Whether to run the full-trajectory ablation.
    pub full_trajectory: bool,
    /// Camera size.
    pub image_size: u32,
}

/// The generalist's proposal horizon H that `reproduce` trains with: `vla_actions_per_query` must divide it.
pub const VLA_HORIZON: usize = 50;

/// Why a profile was refused. A field's error names the field as it is spelled in the profile's JSON.
#[derive(Debug, thiserror::Error)]
pub enum ProfileError {
    /// Neither one of [`Profile::NAMES`] nor an existing file.
    #[error("{0:?} is neither a profile name (tiny, demo, default) nor a profile JSON file")]
    Unknown(String),
    /// The profile file exists but could not be read.
    #[error("cannot read {path}: {source}")]
    Read {
        /// The file.
        path: PathBuf,
        /// Why.
        source: std::io::Error,
    },
    /// The text is not JSON, or not a JSON object.
    #[error("not a profile JSON object: {0}")]
    Syntax(String),
    /// A field that is unknown, missing, of the wrong type or out of range.
    #[error("{field}: {reason}")]
    Field {
        /// The field's name in the JSON.
        field: String,
        /// What is wrong with it, and the accepted values where there is a range.
        reason: String,
    },
}

impl Profile {
    /// The profiles built in: `tiny` (the CI end-to-end test), `demo` (≤ 5 min), `default` (the paper's budgets).
    pub const NAMES: [&'static str; 3] = ["tiny", "demo", "default"];

    /// The built-in profile `name` (one of [`Profile::NAMES`]).
    pub fn named(name: &str) -> Option<Self> {
        let base = Profile {
            name: name.into(),
            // 300 demonstrations, 100 per evaluated item: with 100 demonstrations over all ten items 12000 steps
            // gained nothing over 6000 (VLA@5 16/60 vs 17/60), with 300 over ten they reached 28–29/60, and with
            // 300 over the three evaluated items 41/60 (measured with the generalist-premise commands of
            // BENCHMARKS.md).
            demo_episodes: 300,
            demo_noise: 0.15,
            dart: true,
            train_on_eval_items: true,
            cable_demo_noise: 0.01,
            vla_profile: ProfileArg::Default,
            // 288k samples, sized to the stage's 8-minute budget on 2 cores (2 shards, 5 actions per query, the
            // ReLU-16 keypoint stem); on the three evaluated items they reach VLA@10 44/60 and VLA@5 50/60
            // (BENCHMARKS.md).
            vla_steps: Some(9000),
            vla_lr: 2e-3,
            // Quality-neutral (VLA@10/@5 21/28 vs 21/29 of 60) and 1.37× the samples/s of one query per action.
            vla_actions_per_query: 5,
            vla_keypoint_hidden: routerlt_learn::vla::KEYPOINT_HIDDEN,
            vla_keypoint_relu: true,
            grad_shards: 2,
            vla_dagger_rounds: 0,
            vla_dagger_episodes: 100,
            vla_dagger_steps: 3000,
            // 1800, not 2000: the stage fits its 4-minute budget with margin (2000 steps take 210–232 s of training
            // alone, 3 min 59.9 s in all), at a held-out reconstruction of 18.2 % instead of 17.5 % of the
            // mean-token predictor's MSE.
            encoder_steps: 1800,
            specialist_episodes: 200,
            specialist_eval_every: 4_000,
            specialist_eval_episodes: 20,
            specialist_demo_episodes: 300,
            specialist_offline_updates: 2_000,
            specialist_hidden: 256,
            specialist_batch: 256,
            routing_episodes: 60,
            routing_entry_every: 0,
            router_epochs: 100,
            relabel_rounds: 1,
            relabel_episodes: 0,
            relabel_tolerance: 0,
            eval_episodes: 60,
            image_only: true,
            full_trajectory: true,
            image_size: 64,
        };
        Some(match name {
            "default" => base,
            // ≤ 5 minutes on 2 cores after the build: the small generalist, short RL, one seed.
            "demo" => Profile {
                demo_episodes: 60,
                vla_steps: Some(1000),
                vla_lr: 1e-3,
                // The demo keeps the generalist it was measured with: one query per action, one shard, the first
                // keypoint stem.
                vla_actions_per_query: 1,
                vla_keypoint_hidden: 32,
                vla_keypoint_relu: false,
                grad_shards: 1,
                // With 300 encoder steps the demo takes 321 s on an idle machine (encoder 64 s); 150 steps bring
                // it under 5 minutes.
                encoder_steps: 150,
                specialist_episodes: 20,
                specialist_eval_every: 0,
                specialist_eval_episodes: 6,
                specialist_offline_updates: 300,
                specialist_hidden: 128,
                specialist_batch: 128,
                routing_episodes: 16,
                router_epochs: 40,
                relabel_rounds: 0,
                eval_episodes: 20,
                image_only: false,
                full_trajectory: false,
                ..base
            },
            "tiny" => Profile {
                demo_episodes: 4,
                specialist_offline_updates: 20,
                specialist_eval_every: 0,
                specialist_eval_episodes: 1,
                specialist_hidden: 32,
                specialist_batch: 32,
                vla_profile: ProfileArg::Tiny,
                vla_steps: Some(30),
                encoder_steps: 30,
                specialist_episodes: 2,
                routing_episodes: 4,
                // The tiny generalist (30 steps on 4 demonstrations) never reaches the item, so without this its
                // labels hold no π_1 decision and CI would never fit or evaluate a learned router.
                routing_entry_every: 2,
                router_epochs: 3,
                // One round of two rollouts: CI exercises the relabel path and its evaluation in seconds.
                relabel_rounds: 1,
                relabel_episodes: 2,
                eval_episodes: 2,
                image_size: 32,
                ..base
            },
            _ => return None,
        })
    }

    /// What `--profile SPEC` names: a built-in profile, or else the profile JSON file at that path. A name wins
    /// over a file of the same name in the working directory; `./tiny` names the file.
    pub fn resolve(spec: &str) -> Result<Self, ProfileError> {
        if let Some(p) = Profile::named(spec) {
            return Ok(p);
        }
        let path = Path::new(spec);
        if !path.is_file() {
            return Err(ProfileError::Unknown(spec.to_string()));
        }
        let text =
            std::fs::read_to_string(path).map_err(|source| ProfileError::Read { path: path.into(), source })?;
        Profile::from_json(&text)
    }

    /// A profile from its JSON text, checked ([`Profile::check`]).
    pub fn from_json(text: &str) -> Result<Self, ProfileError> {
        let value: serde_json::Value =
            serde_json::from_str(text).map_err(|e| ProfileError::Syntax(e.to_string()))?;
        let Some(fields) = value.as_object() else {
            return Err(ProfileError::Syntax("the top level is not an object".into()));
        };
        let field = |field: &str, reason: String| ProfileError::Field { field: field.to_string(), reason };
        let template = match serde_json::to_value(Profile::named("default").unwrap()) {
            Ok(serde_json::Value::Object(t)) => t,
            _ => unreachable!("a profile serializes as a JSON object"),
        };
        if let Some(k) = fields.keys().find(|k| !template.contains_key(k.as_str())) {
            return Err(field(k, "unknown field (`routerlt reproduce --print-profile default` lists them)".into()));
        }
        if let Some(k) = template.keys().find(|k| !fields.contains_key(k.as_str())) {
            return Err(field(k, "missing (a profile file gives every field)".into()));
        }
        // serde_json's type errors name a line and a column but not the field, so each value is tried alone in
        // an otherwise valid profile: the first that fails names the field.
        for (k, v) in fields {
            let mut probe = template.clone();
            probe.insert(k.clone(), v.clone());
            if let Err(e) = serde_json::from_value::<Profile>(serde_json::Value::Object(probe)) {
                return Err(field(k, e.to_string()));
            }
        }
        let profile: Profile = serde_json::from_value(value).map_err(|e| ProfileError::Syntax(e.to_string()))?;
        profile.check()?;
        // The name labels the report and the default run directory: an edited copy that kept a built-in name
        // would present other budgets as that profile's.
        if Profile::named(&profile.name).is_some_and(|named| named != profile) {
            let why =
                "is a built-in profile's name, and these budgets differ from it; give the edited profile its own";
            return Err(field("name", format!("{:?} {why}", profile.name)));
        }
        Ok(profile)
    }

    /// The profile as pretty JSON, in field order: what `--print-profile` prints and `--profile FILE` reads.
    pub fn to_json(&self) -> String {
        serde_json::to_string_pretty(self).expect("a profile serializes")
    }

    /// Whether every budget is one the stages accept: the ranges are those of the corresponding commands' flags
    /// (`demos --episodes`, `train specialist --hidden`, …), so a bad profile file is refused before the first
    /// stage runs rather than hours later at the stage that reads the field.
    pub fn check(&self) -> Result<(), ProfileError> {
        use routerlt_learn::limits::{MAX_BATCH, MAX_WIDTH};
        let bad = |field: &str, reason: String| Err(ProfileError::Field { field: field.to_string(), reason });
        if self.name.is_empty() || self.name.contains(['/', '\\']) || self.name == "." || self.name == ".." {
            return bad(
                "name",
                format!("{:?}: must be a non-empty folder name (it names runs/<task>-<name>)", self.name),
            );
        }
        let ranges: [(&str, u64, u64, u64); 17] = [
            ("demo_episodes", self.demo_episodes as u64, 1, 100_000),
            ("vla_steps", self.vla_steps.unwrap_or(1) as u64, 1, 10_000_000),
            ("vla_actions_per_query", self.vla_actions_per_query as u64, 1, VLA_HORIZON as u64),
            ("vla_keypoint_hidden", self.vla_keypoint_hidden as u64, 1, MAX_WIDTH as u64),
            ("grad_shards", self.grad_shards as u64, 1, 32),
            ("vla_dagger_rounds", self.vla_dagger_rounds as u64, 0, 100),
            ("vla_dagger_episodes", self.vla_dagger_episodes as u64, 1, 100_000),
            ("vla_dagger_steps", self.vla_dagger_steps as u64, 1, 10_000_000),
            ("encoder_steps", self.encoder_steps as u64, 1, 1_000_000),
            ("specialist_episodes", self.specialist_episodes as u64, 1, 1_000_000),
            ("specialist_hidden", self.specialist_hidden as u64, 1, MAX_WIDTH as u64),
            ("specialist_batch", self.specialist_batch as u64, 1, MAX_BATCH as u64),
            ("routing_episodes", self.routing_episodes as u64, 1, 100_000),
            ("router_epochs", self.router_epochs as u64, 1, 1_000_000),
            (
                "relabel_rounds",
                u64::from(self.relabel_rounds),
                0,
                u64::from(routerlt_learn::router::MAX_RELABEL_ROUNDS),
            ),
            ("eval_episodes", self.eval_episodes as u64, 1, 100_000),
            ("image_size", u64::from(self.image_size), 8, routerlt_learn::vla::MAX_IMAGE_SIZE as u64),
        ];
        if let Some(&(f, v, lo, hi)) = ranges.iter().find(|(_, v, lo, hi)| !(lo..=hi).contains(&v)) {
            return bad(f, format!("{v} is not in {lo}..={hi}"));
        }
        if !VLA_HORIZON.is_multiple_of(self.vla_actions_per_query) {
            return bad(
                "vla_actions_per_query",
                format!(
                    "{} does not divide the generalist's horizon H = {VLA_HORIZON}",
                    self.vla_actions_per_query
                ),
            );
        }
        // 0 means "as many as the routing episodes"; an explicit count needs one training and one validation
        // rollout, as `train router --relabel-episodes`.
        if self.relabel_episodes != 0 && !(2..=100_000).contains(&self.relabel_episodes) {
            return bad("relabel_episodes", format!("{} is not 0 or in 2..=100000", self.relabel_episodes));
        }
        for (f, v) in [("demo_noise", self.demo_noise), ("cable_demo_noise", self.cable_demo_noise)] {
            if !(v.is_finite() && v >= 0.0) {
                return bad(f, format!("{v}: must be a finite σ ≥ 0"));
            }
        }
        if !(self.vla_lr.is_finite() && self.vla_lr > 0.0) {
            return bad("vla_lr", format!("{}: must be finite and > 0", self.vla_lr));
        }
        Ok(())
    }
}

/// A clap value enum as its flag value (`tiny`, not `Tiny`), so a profile file spells a choice as the command
/// line does.
mod flag_value {
    use clap::ValueEnum;
    use serde::{Deserialize, Deserializer, Serializer, de::Error};

    pub fn serialize<S: Serializer, T: ValueEnum>(v: &T, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_str(v.to_possible_value().expect("no variant is skipped").get_name())
    }

    pub fn deserialize<'de, D: Deserializer<'de>, T: ValueEnum>(d: D) -> Result<T, D::Error> {
        let s = String::deserialize(d)?;
        T::from_str(&s, false).map_err(|_| {
            let names: Vec<String> = T::value_variants()
                .iter()
                .filter_map(|v| Some(v.to_possible_value()?.get_name().to_string()))
                .collect();
            D::Error::custom(format!("{s:?}: expected one of {}", names.join(", ")))
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn field_of(e: ProfileError) -> String {
        match e {
            ProfileError::Field { field, .. } => field,
            other => panic!("expected a field error, got {other}"),
        }
    }

    #[test]
    fn every_named_profile_round_trips_through_its_json() {
        for name in Profile::NAMES {
            let p = Profile::named(name).unwrap();
            p.check().unwrap();
            assert_eq!(Profile::from_json(&p.to_json()).unwrap(), p, "{name}");
        }
        assert!(Profile::named("huge").is_none());
    }

    #[test]
    fn a_generalist_preset_is_spelled_as_its_flag_value() {
        let v: serde_json::Value = serde_json::from_str(&Profile::named("tiny").unwrap().to_json()).unwrap();
        assert_eq!(v["vla_profile"], "tiny");
    }

    #[test]
    fn an_unknown_or_missing_field_is_refused_naming_it() {
        let mut v = serde_json::to_value(Profile::named("tiny").unwrap()).unwrap();
        v["eval_episodez"] = 3.into();
        let e = Profile::from_json(&v.to_string()).unwrap_err();
        assert!(e.to_string().starts_with("eval_episodez: unknown field"), "{e}");
        assert_eq!(field_of(e), "eval_episodez");
        let mut v = serde_json::to_value(Profile::named("tiny").unwrap()).unwrap();
        v.as_object_mut().unwrap().remove("router_epochs");
        assert_eq!(field_of(Profile::from_json(&v.to_string()).unwrap_err()), "router_epochs");
    }

    #[test]
    fn a_bad_value_is_refused_naming_its_field() {
        let bad = |field: &str, value: serde_json::Value| {
            let mut v = serde_json::to_value(Profile::named("tiny").unwrap()).unwrap();
            v[field] = value;
            let e = Profile::from_json(&v.to_string()).unwrap_err();
            assert!(e.to_string().starts_with(&format!("{field}: ")), "{e}");
            assert_eq!(field_of(e), field);
        };
        // Of the wrong type (found by serde) …
        bad("vla_profile", "huge".into());
        bad("demo_episodes", "four".into());
        bad("eval_episodes", (-1).into());
        bad("image_only", 1.into());
        // … and out of range (found by `check`).
        bad("grad_shards", 0.into());
        bad("image_size", 4.into());
        bad("vla_actions_per_query", 7.into());
        bad("relabel_episodes", 1.into());
        bad("relabel_rounds", 11.into());
        bad("vla_lr", 0.into());
        bad("name", "../elsewhere".into());
        // An edited copy that kept its built-in name.
        let mut v = serde_json::to_value(Profile::named("tiny").unwrap()).unwrap();
        v["eval_episodes"] = 7.into();
        assert_eq!(field_of(Profile::from_json(&v.to_string()).unwrap_err()), "name");
    }

    #[test]
    fn a_spec_is_a_name_or_else_a_file_and_anything_else_is_refused() {
        assert_eq!(Profile::resolve("demo").unwrap(), Profile::named("demo").unwrap());
        let tmp = tempfile::tempdir().unwrap();
        let file = tmp.path().join("mine.json");
        let mine = Profile { name: "mine".into(), eval_episodes: 7, ..Profile::named("tiny").unwrap() };
        std::fs::write(&file, mine.to_json()).unwrap();
        assert_eq!(Profile::resolve(file.to_str().unwrap()).unwrap(), mine);
        let missing = tmp.path().join("absent.json");
        assert!(matches!(Profile::resolve(missing.to_str().unwrap()), Err(ProfileError::Unknown(_))));
        std::fs::write(&file, "{ not json").unwrap();
        assert!(matches!(Profile::resolve(file.to_str().unwrap()), Err(ProfileError::Syntax(_))));
        std::fs::write(&file, "[1, 2]").unwrap();
        assert!(matches!(Profile::resolve(file.to_str().unwrap()), Err(ProfileError::Syntax(_))));
    }
}
