//! One demonstration end to end: draw the layout and the script from the episode seed, run the
//! physics, label the trace, judge success. The generator, the benchmarks and the tests all go
//! through [`run_demo`].

use serde::Serialize;

use crate::label::{self, LabelParams};
use crate::scene::{Embodiment, Scene};
use crate::synth::arm::{Arm, ArmError};
use crate::synth::script::Plan;
use crate::synth::sim::{EffectorGeometry, SceneInstance, TickRecord, Trace, World};
use crate::vocab::phase::Phase;
use crate::vocab::seed::{self, Stream};

/// Physics time given to the objects to settle on the table before the script starts.
const SETTLE_S: f64 = 0.25;
/// A placed object counts as at rest below this speed.
const REST_SPEED_MPS: f64 = 0.01;
/// Longest wait after the script for a released object to come to rest.
const SETTLE_WAIT_MAX_S: f64 = 3.0;

/// A simulated, labelled demonstration.
#[derive(Clone, Debug)]
pub struct Demo {
    pub episode_seed: u64,
    pub embodiment: Embodiment,
    pub layout: SceneInstance,
    pub plan: Plan,
    pub trace: Trace,
    /// Tick index of every recorded frame.
    pub frame_ticks: Vec<usize>,
    /// Auto-label of every recorded frame.
    pub labels: Vec<Phase>,
    pub outcome: Outcome,
    /// Physics steps taken, settling included.
    pub physics_steps: u64,
    /// The arm's joint angles at every recorded frame of a robot demonstration ([`with_arm`]);
    /// empty without an arm and in human demonstrations (the arm is parked).
    pub arm_q_rad: Vec<Vec<f64>>,
}

/// How the demonstration ended.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Outcome {
    /// The object ends at rest, on the table, inside the place region, out of the digits.
    pub success: bool,
    pub final_object_position_m: [f64; 3],
    pub final_object_speed_mps: f64,
    pub inside_place_region: bool,
    /// The first recorded frame whose TCP the arm could not reach (a failed demonstration).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub arm_unreachable_frame: Option<usize>,
}

fn norm(v: &[f64; 3]) -> f64 {
    (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt()
}

fn judge(trace: &Trace) -> Outcome {
    let Some(last) = trace.ticks.last() else {
        return Outcome {
            success: false,
            final_object_position_m: [0.0; 3],
            final_object_speed_mps: 0.0,
            inside_place_region: false,
            arm_unreachable_frame: None,
        };
    };
    let position = last.object_position_m;
    let speed = norm(&last.object_velocity_mps);
    let inside = trace
        .context
        .place_region
        .contains([position[0], position[1]]);
    let released = !(last.digit_touch[0] || last.digit_touch[1]);
    Outcome {
        success: inside && released && last.object_on_table && speed < REST_SPEED_MPS,
        final_object_position_m: position,
        final_object_speed_mps: speed,
        inside_place_region: inside,
        arm_unreachable_frame: None,
    }
}

impl Demo {
    /// The TCP (RH20T's axes, world frame) at every recorded frame.
    pub fn frame_tcps(&self) -> Vec<nalgebra::Isometry3<f64>> {
        self.frame_ticks
            .iter()
            .map(|&t| crate::scene::camera::rh20t_tcp(&self.trace.ticks[t].effector_pose()))
            .collect()
    }

    /// The script's intended phase at every recorded frame (evaluation only).
    pub fn intended(&self) -> Vec<Phase> {
        self.frame_ticks
            .iter()
            .map(|&t| self.trace.ticks[t].intended)
            .collect()
    }

    /// Fraction of frames whose auto-label equals the script's intended phase.
    pub fn label_agreement(&self) -> f64 {
        label::agreement(&self.labels, &self.intended())
    }

    pub fn frame_count(&self) -> usize {
        self.labels.len()
    }
}

/// How densely frames are recorded in each phase: a factor F records F times the frames (the
/// frame spacing inside that phase is `ticks_per_frame / F` physics ticks). Physically
/// consistent: extra frames are real intermediate states, not duplicates.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FrameSampling {
    pub factors: [f64; Phase::COUNT],
}

impl Default for FrameSampling {
    fn default() -> Self {
        FrameSampling {
            factors: [1.0; Phase::COUNT],
        }
    }
}

/// A frame sampling that cannot be honoured.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error(
    "oversampling {phase} by {factor}: expected a factor in [1, {max}] (physics ticks per frame)"
)]
pub struct SamplingError {
    pub phase: Phase,
    pub factor: f64,
    pub max: usize,
}

impl FrameSampling {
    /// Checks every factor against the scene's ticks per frame.
    pub fn check(&self, ticks_per_frame: usize) -> Result<(), SamplingError> {
        for phase in Phase::ALL {
            let factor = self.factors[phase.index()];
            if !(1.0..=ticks_per_frame as f64).contains(&factor) {
                return Err(SamplingError {
                    phase,
                    factor,
                    max: ticks_per_frame,
                });
            }
        }
        Ok(())
    }

    /// Tick of every frame, given each tick's label. Uniform sampling gives exactly every
    /// `ticks_per_frame`-th tick.
    pub fn frame_ticks(&self, tick_labels: &[Phase], ticks_per_frame: usize) -> Vec<usize> {
        let mut ticks = Vec::new();
        let mut position = 0.0f64;
        while (position.round() as usize) < tick_labels.len() {
            let tick = position.round() as usize;
            ticks.push(tick);
            position += ticks_per_frame as f64 / self.factors[tick_labels[tick].index()];
        }
        ticks
    }
}

/// Runs the demonstration of `embodiment` for episode seed `episode_seed`, uniform frames.
pub fn run_demo(scene: &Scene, episode_seed: u64, embodiment: Embodiment) -> Demo {
    run_demo_sampled(scene, episode_seed, embodiment, &FrameSampling::default())
}

/// Runs a demonstration and records frames with `sampling` (checked by the caller with
/// [`FrameSampling::check`]).
pub fn run_demo_sampled(
    scene: &Scene,
    episode_seed: u64,
    embodiment: Embodiment,
    sampling: &FrameSampling,
) -> Demo {
    let layout = SceneInstance::sample(scene, episode_seed);
    let geometry = EffectorGeometry::for_embodiment(scene, embodiment);
    let stream = match embodiment {
        Embodiment::Robot => Stream::RobotScript,
        Embodiment::Human => Stream::HumanScript,
    };
    let plan = Plan::new(
        scene,
        &layout,
        &geometry,
        &mut seed::rng(episode_seed, stream),
    );
    let mut world = World::new(scene, &layout, geometry, plan.start_tcp());
    world.settle(SETTLE_S);
    let dt_s = scene.dt_s();
    let tick_count = plan.tick_count(dt_s);
    let mut ticks: Vec<TickRecord> = (1..=tick_count)
        .map(|i| world.step(&plan.command_at(i as f64 * dt_s, dt_s)))
        .collect();
    // A released object still rolling when the script ends (a ball) is watched, effector
    // held, until it comes to rest, up to a bound.
    let wait_ticks = (SETTLE_WAIT_MAX_S / dt_s).round() as usize;
    let rolling = |t: &TickRecord| norm(&t.object_velocity_mps) >= REST_SPEED_MPS;
    let mut waited = 0;
    while waited < wait_ticks && ticks.last().is_some_and(rolling) {
        waited += 1;
        ticks.push(world.step(&plan.command_at((tick_count + waited) as f64 * dt_s, dt_s)));
    }
    let trace = Trace {
        context: world.context().clone(),
        ticks,
    };
    let tick_labels = label::label_ticks(&trace, &LabelParams::default());
    let frame_ticks = sampling.frame_ticks(&tick_labels, scene.ticks_per_frame());
    let labels = frame_ticks.iter().map(|&t| tick_labels[t]).collect();
    let outcome = judge(&trace);
    Demo {
        episode_seed,
        embodiment,
        layout,
        plan,
        physics_steps: world.steps(),
        trace,
        frame_ticks,
        labels,
        outcome,
        arm_q_rad: Vec::new(),
    }
}

/// Poses `arm` for every recorded frame of `demo`: a robot demonstration's arm follows the TCP
/// (RH20T's axes) by inverse kinematics, and a TCP it cannot reach fails the demonstration
/// (`outcome.arm_unreachable_frame`); a human demonstration's arm stays parked, so it records
/// no postures.
pub fn with_arm(mut demo: Demo, arm: &Arm) -> Result<Demo, ArmError> {
    match demo.embodiment {
        Embodiment::Robot => {
            let path = arm.follow(&demo.frame_tcps())?;
            if let Some(frame) = path.first_unreachable {
                demo.outcome.success = false;
                demo.outcome.arm_unreachable_frame = Some(frame);
            }
            demo.arm_q_rad = path.q_rad;
        }
        // The renderer draws an arm without recorded postures parked.
        Embodiment::Human => {}
    }
    Ok(demo)
}

/// Per-tick agreement of the labeller with script intent when every tick's positions and
/// aperture carry independent Gaussian noise ([`label::with_tick_noise`]): demonstrations
/// `0..episodes` of `embodiment` (seeds from `seed`), the noise seeded per episode. Returns the
/// agreement over all ticks and the confusion matrix (rows intent, columns label, canonical
/// order).
pub fn tick_noise_agreement(
    scene: &Scene,
    embodiment: Embodiment,
    episodes: u64,
    seed: u64,
    noise: &label::TickNoise,
) -> (f64, Vec<Vec<usize>>) {
    use rayon::prelude::*;
    let per_episode: Vec<Vec<Vec<usize>>> = (0..episodes)
        .into_par_iter()
        .map(|e| {
            let episode_seed = seed::episode_seed(seed, e);
            let demo = run_demo(scene, episode_seed, embodiment);
            let noisy =
                label::with_tick_noise(&demo.trace, noise, seed::derive(episode_seed, 0x71C4));
            let labels = label::label_ticks(&noisy, &LabelParams::default());
            let mut confusion = vec![vec![0; Phase::COUNT]; Phase::COUNT];
            for (tick, got) in demo.trace.ticks.iter().zip(&labels) {
                confusion[tick.intended.index()][got.index()] += 1;
            }
            confusion
        })
        .collect();
    let mut confusion = vec![vec![0; Phase::COUNT]; Phase::COUNT];
    for c in &per_episode {
        for (row, add) in confusion.iter_mut().zip(c) {
            for (x, y) in row.iter_mut().zip(add) {
                *x += y;
            }
        }
    }
    let total: usize = confusion.iter().flatten().sum();
    let diagonal: usize = (0..Phase::COUNT).map(|i| confusion[i][i]).sum();
    (diagonal as f64 / total.max(1) as f64, confusion)
}

/// Agreement of the proprioception labeller ([`crate::label::proprio`]) with the full-state labels
/// at one noise level.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct ProprioAgreement {
    pub noise: crate::label::proprio::ProprioNoise,
    /// Samples compared (all episodes).
    pub samples: usize,
    /// Fraction of samples whose labels agree.
    pub agreement: f64,
    /// Per full-state phase (canonical order): samples of it, and the fraction labelled alike.
    pub phase_samples: Vec<usize>,
    pub phase_agreement: Vec<Option<f64>>,
    /// Sample counts, rows the full-state phase, columns the proprioception labeller's
    /// (canonical order).
    pub confusion: Vec<Vec<usize>>,
}

/// Runs the robot demonstrations of episodes `0..episodes` (seeds from `seed`), samples each
/// trace as noisy proprioception at every noise level (the noise seeded per episode and by the
/// level's position jitter)
/// and compares [`crate::label::proprio::label_proprio`] with the full-state labels at the same ticks.
pub fn proprio_agreement(
    scene: &Scene,
    episodes: u64,
    seed: u64,
    noises: &[crate::label::proprio::ProprioNoise],
    params: &crate::label::proprio::ProprioParams,
) -> Vec<ProprioAgreement> {
    use rayon::prelude::*;
    let per_episode: Vec<Vec<[Vec<Phase>; 2]>> = (0..episodes)
        .into_par_iter()
        .map(|e| {
            let episode_seed = seed::episode_seed(seed, e);
            let demo = run_demo(scene, episode_seed, Embodiment::Robot);
            let truth = label::label_ticks(&demo.trace, &LabelParams::default());
            noises
                .iter()
                .map(|noise| {
                    // Seeded by the level itself (in micrometres), so a level's figures do not
                    // depend on which other levels are asked for.
                    let level = (noise.position_sd_m * 1e6).round() as u64;
                    let (ticks, samples) = crate::label::proprio::samples_from_trace(
                        &demo.trace,
                        noise,
                        seed::derive(episode_seed, 0x9B0_0000 + level),
                    );
                    let got = crate::label::proprio::label_proprio(&samples, params);
                    [ticks.iter().map(|&t| truth[t]).collect(), got]
                })
                .collect()
        })
        .collect();
    noises
        .iter()
        .enumerate()
        .map(|(n, noise)| {
            let (mut total, mut agree) = (0usize, 0usize);
            let mut per = [(0usize, 0usize); Phase::COUNT];
            let mut confusion = vec![vec![0usize; Phase::COUNT]; Phase::COUNT];
            for episode in &per_episode {
                let [truth, got] = &episode[n];
                for (t, g) in truth.iter().zip(got) {
                    total += 1;
                    confusion[t.index()][g.index()] += 1;
                    per[t.index()].0 += 1;
                    if t == g {
                        agree += 1;
                        per[t.index()].1 += 1;
                    }
                }
            }
            ProprioAgreement {
                noise: *noise,
                samples: total,
                agreement: agree as f64 / total.max(1) as f64,
                phase_samples: per.iter().map(|p| p.0).collect(),
                phase_agreement: per
                    .iter()
                    .map(|&(n, a)| (n > 0).then(|| a as f64 / n as f64))
                    .collect(),
                confusion,
            }
        })
        .collect()
}
