//! Scripted demonstrations: a timeline of phase segments for one embodiment, drawn from the
//! scene's timing profile and the episode's script stream, turned into one [`Command`] per
//! physics tick.
//!
//! Motion follows minimum-jerk profiles (Flash & Hogan): human reaching is well described by
//! them, and their zero velocity and acceleration at both ends keep grasps from being jerked
//! loose. The sequence is Nothing (idle) -> Reaching (to a pre-grasp point, optional Nothing
//! pause, descent) -> Grasping (close to contact, squeeze, settle) -> Lifting -> optional
//! Holding -> Transporting -> Placing -> Releasing -> Nothing (withdraw and wait).

use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use rand::Rng;

use crate::phase::Phase;
use crate::scene::{DurationDist, Embodiment, Range, Scene, TimingProfile};
use crate::scene::{FINGERTIP_CLEARANCE_M, GRASP_CLEARANCE_M};
use crate::sim::{Command, EffectorGeometry, SceneInstance, Shape};

/// Digits close this far past the object's surface so the motors saturate at the grip force.
const SQUEEZE_DEPTH_M: f64 = 0.02;
/// The first closing stage stops this far short of the object's surface.
const CONTACT_STANDOFF_M: f64 = 0.0005;
/// While open, the digit target sits this far beyond the opening limit, so the digits rest
/// against their stops with a preload instead of swinging on their motors when the arm
/// accelerates.
const OPEN_PRELOAD_M: f64 = 0.002;

/// Minimum-jerk progress for normalised time `tau` in [0, 1].
pub fn min_jerk(tau: f64) -> f64 {
    let t = tau.clamp(0.0, 1.0);
    t * t * t * (10.0 + t * (-15.0 + 6.0 * t))
}

/// One scripted segment: the TCP moves from `tcp_from_m` to `tcp_to_m` during the first
/// `move_fraction` of the segment and then rests; the digit target passes through `digit_keys`
/// (fraction of the segment, target), minimum-jerk between keys.
#[derive(Clone, Debug, PartialEq)]
pub struct Segment {
    pub phase: Phase,
    pub start_s: f64,
    pub duration_s: f64,
    pub tcp_from_m: Vector3<f64>,
    pub tcp_to_m: Vector3<f64>,
    pub move_fraction: f64,
    pub digit_keys: Vec<(f64, f64)>,
}

impl Segment {
    fn end_s(&self) -> f64 {
        self.start_s + self.duration_s
    }

    fn tcp_at(&self, tau: f64) -> Vector3<f64> {
        let progress = min_jerk(tau / self.move_fraction);
        self.tcp_from_m + (self.tcp_to_m - self.tcp_from_m) * progress
    }

    fn digit_at(&self, tau: f64) -> f64 {
        let keys = &self.digit_keys;
        for pair in keys.windows(2) {
            let ((f0, s0), (f1, s1)) = (pair[0], pair[1]);
            if tau <= f1 {
                let local = if f1 > f0 { (tau - f0) / (f1 - f0) } else { 1.0 };
                return s0 + (s1 - s0) * min_jerk(local);
            }
        }
        keys.last().map(|&(_, s)| s).unwrap_or_default()
    }
}

/// The sampled durations of one demonstration (seconds; `None` when the optional phase is
/// skipped).
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct Timing {
    pub idle_s: f64,
    pub reaching_s: f64,
    pub pause_s: Option<f64>,
    pub grasping_s: f64,
    pub lifting_s: f64,
    pub holding_s: Option<f64>,
    pub transporting_s: f64,
    pub placing_s: f64,
    pub releasing_s: f64,
    pub retreat_s: f64,
}

impl Timing {
    pub fn sample(profile: &TimingProfile, rng: &mut impl Rng) -> Timing {
        let mut draw = |dist: &DurationDist| dist.sample(rng);
        let idle_s = draw(&profile.idle_s);
        let reaching_s = draw(&profile.reaching_s);
        let pause_s = draw(&profile.pause_s);
        let grasping_s = draw(&profile.grasping_s);
        let lifting_s = draw(&profile.lifting_s);
        let holding_s = draw(&profile.holding_s);
        let transporting_s = draw(&profile.transporting_s);
        let placing_s = draw(&profile.placing_s);
        let releasing_s = draw(&profile.releasing_s);
        let retreat_s = draw(&profile.retreat_s);
        // Coin flips after the durations, so a probability change leaves durations unchanged.
        let pause = rng.random_bool(profile.pause_probability);
        let hold = rng.random_bool(profile.holding_probability);
        Timing {
            idle_s,
            reaching_s,
            pause_s: pause.then_some(pause_s),
            grasping_s,
            lifting_s,
            holding_s: hold.then_some(holding_s),
            transporting_s,
            placing_s,
            releasing_s,
            retreat_s,
        }
    }
}

/// A whole scripted demonstration.
#[derive(Clone, Debug)]
pub struct Plan {
    pub segments: Vec<Segment>,
    pub timing: Timing,
    /// TCP orientation, constant for the demonstration (yaw about world z).
    pub rotation: UnitQuaternion<f64>,
    /// Width the digits close across.
    pub grasp_width_m: f64,
}

/// Grasp yaw and width: boxes are taken across their narrower side, round objects across a
/// diameter.
fn grasp_axis(shape: &Shape, object_yaw_rad: f64) -> (f64, f64) {
    match *shape {
        Shape::Box { size_m } => {
            let (width, yaw) = if size_m[0] <= size_m[1] {
                (size_m[0], object_yaw_rad)
            } else {
                (size_m[1], object_yaw_rad + std::f64::consts::FRAC_PI_2)
            };
            // A parallel grasp is symmetric under a half turn: keep the yaw in [-pi/2, pi/2] so
            // the hand's forearm points back towards the demonstrator.
            let wrapped = (yaw + std::f64::consts::FRAC_PI_2).rem_euclid(std::f64::consts::PI)
                - std::f64::consts::FRAC_PI_2;
            (width, wrapped)
        }
        Shape::Cylinder { radius_m, .. } | Shape::Sphere { radius_m } => (2.0 * radius_m, 0.0),
    }
}

impl Plan {
    pub fn new(
        scene: &Scene,
        layout: &SceneInstance,
        geometry: &EffectorGeometry,
        rng: &mut impl Rng,
    ) -> Plan {
        let timing = Timing::sample(scene.timing(geometry.embodiment), rng);
        let motion = &scene.motion;
        let jitter = motion.home_jitter_m;
        let home = Vector3::from(motion.home_m)
            + Vector3::from_fn(|_, _| Range::symmetric(jitter).sample(rng));
        let yaw_jitter = Range::symmetric(motion.grasp_yaw_jitter_rad).sample(rng);
        let target = &layout.target;
        let (grasp_width_m, yaw) = grasp_axis(&target.shape, target.yaw_rad);
        let rotation = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw + yaw_jitter);

        let table_top = scene.table.height_m;
        // Fingertips just above the table, TCP never below the object's centre, and the palm
        // clear of the object's top: a tall object is grasped below its top.
        let top = target.position_m[2] + 0.5 * target.shape.height_m();
        let grasp_z = (table_top + FINGERTIP_CLEARANCE_M + geometry.tcp_above_tips_m())
            .max(target.position_m[2])
            .max(top + GRASP_CLEARANCE_M - geometry.palm_bottom_above_tcp_m());
        let grasp = Vector3::new(target.position_m[0], target.position_m[1], grasp_z);
        let pregrasp = grasp + Vector3::z() * motion.approach_height_m;
        let lifted = grasp + Vector3::z() * motion.lift_height_m;
        let above_place =
            Vector3::new(layout.place_target_m[0], layout.place_target_m[1], lifted.z);
        let placed = Vector3::new(above_place.x, above_place.y, grasp_z);
        let withdrawn = placed + Vector3::z() * motion.approach_height_m;

        let open = 0.5 * geometry.max_opening_m;
        let rest_open = open + OPEN_PRELOAD_M;
        let contact = 0.5 * grasp_width_m + CONTACT_STANDOFF_M;
        let squeeze = 0.5 * grasp_width_m - SQUEEZE_DEPTH_M;

        let mut builder = TimelineBuilder::default();
        builder.push(
            Phase::Nothing,
            timing.idle_s,
            home,
            home,
            1.0,
            vec![(0.0, rest_open)],
        );
        let (leg1, leg2) = (0.75 * timing.reaching_s, 0.25 * timing.reaching_s);
        builder.push(
            Phase::Reaching,
            leg1,
            home,
            pregrasp,
            1.0,
            vec![(0.0, rest_open)],
        );
        if let Some(pause) = timing.pause_s {
            builder.push(
                Phase::Nothing,
                pause,
                pregrasp,
                pregrasp,
                1.0,
                vec![(0.0, rest_open)],
            );
        }
        builder.push(
            Phase::Reaching,
            leg2,
            pregrasp,
            grasp,
            1.0,
            vec![(0.0, rest_open)],
        );
        builder.push(
            Phase::Grasping,
            timing.grasping_s,
            grasp,
            grasp,
            1.0,
            vec![(0.0, open), (0.65, contact), (0.8, squeeze)],
        );
        let hold = vec![(0.0, squeeze)];
        builder.push(
            Phase::Lifting,
            timing.lifting_s,
            grasp,
            lifted,
            1.0,
            hold.clone(),
        );
        if let Some(holding) = timing.holding_s {
            builder.push(Phase::Holding, holding, lifted, lifted, 1.0, hold.clone());
        }
        builder.push(
            Phase::Transporting,
            timing.transporting_s,
            lifted,
            above_place,
            1.0,
            hold.clone(),
        );
        builder.push(
            Phase::Placing,
            timing.placing_s,
            above_place,
            placed,
            1.0,
            hold,
        );
        // A gripper's release command lets go of the squeeze at once, then opens; a hand
        // relaxes its squeeze over the first part of the release (at once, the stored squeeze
        // pops a ball out sideways), then opens.
        let release = match geometry.embodiment {
            Embodiment::Robot => vec![(0.0, 0.5 * grasp_width_m), (0.7, open)],
            Embodiment::Human => vec![(0.0, squeeze), (0.4, contact), (0.8, open)],
        };
        builder.push(
            Phase::Releasing,
            timing.releasing_s,
            placed,
            placed,
            1.0,
            release,
        );
        // Withdraw straight up first (an open digit moving sideways would knock the object),
        // then back home, then wait.
        let retreat_up = 0.25 * timing.retreat_s;
        builder.push(
            Phase::Nothing,
            retreat_up,
            placed,
            withdrawn,
            1.0,
            vec![(0.0, rest_open)],
        );
        builder.push(
            Phase::Nothing,
            0.75 * timing.retreat_s,
            withdrawn,
            home,
            0.6,
            vec![(0.0, rest_open)],
        );

        Plan {
            segments: builder.segments,
            timing,
            rotation,
            grasp_width_m,
        }
    }

    pub fn duration_s(&self) -> f64 {
        self.segments.last().map(Segment::end_s).unwrap_or_default()
    }

    /// Physics ticks the demonstration takes.
    pub fn tick_count(&self, dt_s: f64) -> usize {
        (self.duration_s() / dt_s).ceil() as usize
    }

    pub fn start_tcp(&self) -> Isometry3<f64> {
        let start = self
            .segments
            .first()
            .map(|s| s.tcp_from_m)
            .unwrap_or_default();
        Isometry3::from_parts(Translation3::from(start), self.rotation)
    }

    fn segment_at(&self, time_s: f64) -> &Segment {
        let index = self
            .segments
            .partition_point(|segment| segment.end_s() <= time_s)
            .min(self.segments.len() - 1);
        &self.segments[index]
    }

    /// The command for the physics step that ends at `time_s` and lasts `dt_s` (past the end:
    /// the final rest pose). The TCP target is the pose at the step's end; the digit target is
    /// held through the step, so it and the intended phase are taken at the step's midpoint.
    pub fn command_at(&self, time_s: f64, dt_s: f64) -> Command {
        let tau = |segment: &Segment, t: f64| {
            ((t - segment.start_s) / segment.duration_s).clamp(0.0, 1.0)
        };
        let end = self.segment_at(time_s);
        let mid_time_s = time_s - 0.5 * dt_s;
        let mid = self.segment_at(mid_time_s);
        Command {
            tcp: Isometry3::from_parts(
                Translation3::from(end.tcp_at(tau(end, time_s))),
                self.rotation,
            ),
            digit_target_m: mid.digit_at(tau(mid, mid_time_s)),
            intended: mid.phase,
        }
    }
}

#[derive(Default)]
struct TimelineBuilder {
    segments: Vec<Segment>,
}

impl TimelineBuilder {
    fn push(
        &mut self,
        phase: Phase,
        duration_s: f64,
        tcp_from_m: Vector3<f64>,
        tcp_to_m: Vector3<f64>,
        move_fraction: f64,
        digit_keys: Vec<(f64, f64)>,
    ) {
        let start_s = self.segments.last().map(Segment::end_s).unwrap_or_default();
        self.segments.push(Segment {
            phase,
            start_s,
            duration_s,
            tcp_from_m,
            tcp_to_m,
            move_fraction,
            digit_keys,
        });
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn min_jerk_is_smooth_at_both_ends() {
        // s(t) = 10t^3 - 15t^4 + 6t^5: s(0) = 0, s(1) = 1, s(0.5) = 0.5, s'(0) = s'(1) = 0.
        assert_eq!(min_jerk(0.0), 0.0);
        assert!((min_jerk(1.0) - 1.0).abs() < 1e-12);
        assert!((min_jerk(0.5) - 0.5).abs() < 1e-12);
        let h = 1e-6;
        assert!(min_jerk(h) / h < 1e-9);
        assert!((1.0 - min_jerk(1.0 - h)) / h < 1e-9);
        // Peak velocity 1.875 at t = 0.5.
        let velocity = (min_jerk(0.5 + h) - min_jerk(0.5 - h)) / (2.0 * h);
        assert!((velocity - 1.875).abs() < 1e-6);
    }

    #[test]
    fn box_grasp_takes_the_narrow_side() {
        let shape = Shape::Box {
            size_m: [0.06, 0.04, 0.05],
        };
        let (width, yaw) = grasp_axis(&shape, 0.2);
        assert_eq!(width, 0.04);
        assert!((yaw - (0.2 + std::f64::consts::FRAC_PI_2 - std::f64::consts::PI)).abs() < 1e-12);
    }
}
