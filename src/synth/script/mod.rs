//! Scripted demonstrations: a timeline of phase segments for one embodiment, drawn from the
//! scene's timing profile and the episode's script stream, turned into one [`Command`] per
//! physics tick.
//!
//! The TCP path is a sum of minimum-jerk sub-movements (Flash & Hogan): human reaching is well
//! described by them, their zero velocity and acceleration at both ends keep grasps from being
//! jerked loose, and overlapping ones blend into curved, single-peaked motions. The sequence
//! is Nothing (idle) -> Reaching (to a pre-grasp point, optional Nothing pause, descent) ->
//! Grasping (close to contact, squeeze, settle; or a re-grasp) -> Lifting -> optional Holding
//! -> Transporting -> Placing -> Releasing -> Nothing (withdraw and wait). The phase segments
//! carry the intended phase and the digit target; the sub-movements may span them (a diagonal
//! carry). `[motion.variation]` ([`VariationSpec`]) draws the per-demonstration variation; off,
//! every leg is one straight sub-movement at a constant yaw.

use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use rand::Rng;

use crate::scene::{DurationDist, Embodiment, Range, Scene, TimingProfile, VariationSpec};
use crate::scene::{FINGERTIP_CLEARANCE_M, GRASP_CLEARANCE_M};
use crate::synth::sim::{Command, EffectorGeometry, SceneInstance, Shape};
use crate::vocab::phase::Phase;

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

/// One scripted phase interval: the intended phase and the digit target, which passes through
/// `digit_keys` (fraction of the segment, target), minimum-jerk between keys. Where the TCP
/// goes is the plan's sub-movements, which may span segment boundaries.
#[derive(Clone, Debug, PartialEq)]
pub struct Segment {
    pub phase: Phase,
    pub start_s: f64,
    pub duration_s: f64,
    pub digit_keys: Vec<(f64, f64)>,
    /// Compliant digits ([`Command::digit_yield_m`]) squeezing no deeper than this contact
    /// target: each digit presses only by how far the digit target is inside it. A hand's
    /// release.
    pub yield_contact_m: Option<f64>,
}

impl Segment {
    fn end_s(&self) -> f64 {
        self.start_s + self.duration_s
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

/// One sub-movement (Flash & Hogan's superposition): `displacement` is added over
/// `[start_s, start_s + duration_s]` along a minimum-jerk profile whose time is skewed by
/// `skew` (0: symmetric; > 0: the speed peaks early). Its velocity is zero at both ends, so
/// overlapping sub-movements sum to a smooth path.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SubMove<T> {
    pub start_s: f64,
    pub duration_s: f64,
    pub displacement: T,
    pub skew: f64,
}

impl<T> SubMove<T> {
    /// Fraction of the displacement done at `time_s`, in [0, 1].
    pub fn progress(&self, time_s: f64) -> f64 {
        if self.duration_s <= 0.0 {
            return if time_s >= self.start_s { 1.0 } else { 0.0 };
        }
        let tau = ((time_s - self.start_s) / self.duration_s).clamp(0.0, 1.0);
        min_jerk(tau + self.skew * tau * (1.0 - tau))
    }
}

/// One tremor component: a sinusoid along a world axis.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct Tremor {
    pub axis: usize,
    pub amplitude_m: f64,
    pub frequency_hz: f64,
    pub phase_rad: f64,
}

/// What the variation drew for one demonstration (written to the episode metadata).
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize)]
pub struct Variation {
    /// The reach's via-point (world, m); `None` for a straight reach.
    pub via_m: Option<[f64; 3]>,
    pub hesitation: bool,
    /// Horizontal offset of the pre-grasp point from above the grasp (m).
    pub approach_offset_m: [f64; 2],
    /// Yaw at home relative to the grasp yaw, and on the way back (rad).
    pub wrist_turn_rad: [f64; 2],
    /// Offset of the first grasp attempt (m); `None` without a re-grasp.
    pub regrasp_offset_m: Option<[f64; 2]>,
    /// Fraction of the transport that the lift goes on into; `None` without a diagonal carry.
    pub diagonal_overlap: Option<f64>,
    pub tremor: Vec<Tremor>,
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
    /// Intended phases and digit targets, back to back from t = 0.
    pub segments: Vec<Segment>,
    pub timing: Timing,
    /// TCP position at t = 0 (before tremor) and the sub-movements that add to it.
    pub start_m: Vector3<f64>,
    pub moves: Vec<SubMove<Vector3<f64>>>,
    /// TCP yaw about world z at t = 0 and the sub-movements that turn it.
    pub start_yaw_rad: f64,
    pub yaw_moves: Vec<SubMove<f64>>,
    /// The yaw the digits close at (the grasp axis).
    pub grasp_yaw_rad: f64,
    /// Width the digits close across.
    pub grasp_width_m: f64,
    pub variation: Variation,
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

/// Uniform in [-1, 1].
fn signed(rng: &mut impl Rng) -> f64 {
    rng.random_range(-1.0..=1.0)
}

/// The variation's draws for one demonstration, made in a fixed order whatever is used, so
/// that one probability change leaves the other draws alone.
struct Draws {
    via_along: f64,
    via_side: f64,
    via_up: f64,
    /// Sub-movement timing of the reach's first leg: first ends at, second starts at
    /// (fractions of the leg).
    reach_split: (f64, f64),
    hesitation: bool,
    tilt: f64,
    skews: [f64; 8],
    wrist_turns: [f64; 2],
    regrasp: bool,
    regrasp_offset: f64,
    diagonal: bool,
    overlap: f64,
    tremor: Vec<Tremor>,
}

impl Draws {
    fn sample(spec: &VariationSpec, embodiment: Embodiment, rng: &mut impl Rng) -> Draws {
        let via_along = rng.random_range(0.4..=0.6);
        let via_side = signed(rng);
        let via_up = rng.random_range(0.0..=1.0);
        let hesitation = rng.random_bool(spec.hesitation_probability);
        let first_end = rng.random_range(0.5..=0.7);
        // Overlapping sub-movements blend into one curved, single-peaked reach; a hesitation
        // starts the second as the first ends.
        let second_start = if hesitation {
            first_end + rng.random_range(-0.03..=0.05)
        } else {
            first_end - rng.random_range(0.2..=0.3)
        };
        let tilt = rng.random_range(0.0..=1.0) * spec.approach_tilt_fraction;
        let skews = std::array::from_fn(|_| spec.speed_skew * signed(rng));
        let wrist_turns = [0, 1].map(|_| spec.wrist_turn_rad * signed(rng));
        let regrasp = rng.random_bool(spec.regrasp_probability);
        let regrasp_offset = spec.regrasp_offset_m * rng.random_range(0.5..=1.0);
        let regrasp_sign = if rng.random_bool(0.5) { 1.0 } else { -1.0 };
        let diagonal = rng.random_bool(spec.diagonal_carry_probability);
        let overlap = rng.random_range(0.2..=0.4);
        let tremor = (0..3)
            .map(|axis| Tremor {
                axis,
                amplitude_m: spec.tremor_m * rng.random_range(0.5..=1.0),
                frequency_hz: rng.random_range(8.0..=12.0),
                phase_rad: rng.random_range(0.0..std::f64::consts::TAU),
            })
            .collect();
        let human = embodiment == Embodiment::Human;
        Draws {
            via_along,
            via_side,
            via_up,
            reach_split: (first_end, second_start),
            hesitation,
            tilt,
            skews,
            wrist_turns,
            regrasp,
            regrasp_offset: regrasp_sign * regrasp_offset,
            diagonal: human && diagonal,
            overlap,
            tremor: if human && spec.tremor_m > 0.0 {
                tremor
            } else {
                Vec::new()
            },
        }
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
        let draws = motion
            .variation
            .enabled
            .then(|| Draws::sample(&motion.variation, geometry.embodiment, rng));
        let target = &layout.target;
        let (grasp_width_m, axis_yaw) = grasp_axis(&target.shape, target.yaw_rad);
        let grasp_yaw = axis_yaw + yaw_jitter;
        // The digits close along the TCP's x axis; their faces lie along its y axis, the one
        // direction the open digits can move in beside the object.
        let faces = Vector3::new(-grasp_yaw.sin(), grasp_yaw.cos(), 0.0);

        let table_top = scene.table.height_m;
        // Fingertips just above the table, TCP never below the object's centre, and the palm
        // clear of the object's top: a tall object is grasped below its top.
        let top = target.position_m[2] + 0.5 * target.shape.height_m();
        let grasp_z = (table_top + FINGERTIP_CLEARANCE_M + geometry.tcp_above_tips_m())
            .max(target.position_m[2])
            .max(top + GRASP_CLEARANCE_M - geometry.palm_bottom_above_tcp_m());
        let grasp = Vector3::new(target.position_m[0], target.position_m[1], grasp_z);
        // An oblique descent comes from the home side along the digits' faces.
        let towards_home = if (home - grasp).dot(&faces) >= 0.0 {
            1.0
        } else {
            -1.0
        };
        let tilt = draws.as_ref().map_or(0.0, |d| d.tilt);
        let pregrasp = grasp
            + Vector3::z() * motion.approach_height_m
            + faces * (towards_home * tilt * motion.approach_height_m);
        let first_grasp = match &draws {
            Some(d) if d.regrasp => grasp + faces * d.regrasp_offset,
            _ => grasp,
        };
        let lifted = grasp + Vector3::z() * motion.lift_height_m;
        let above_place =
            Vector3::new(layout.place_target_m[0], layout.place_target_m[1], lifted.z);
        let placed = Vector3::new(above_place.x, above_place.y, grasp_z);
        let withdrawn = placed + Vector3::z() * motion.approach_height_m;

        let open = 0.5 * geometry.max_opening_m;
        let rest_open = open + OPEN_PRELOAD_M;
        let contact = 0.5 * grasp_width_m + CONTACT_STANDOFF_M;
        let squeeze = 0.5 * grasp_width_m - SQUEEZE_DEPTH_M;
        // Moves that carry the object (lift, transport, place: skews 4-6) are skewed half as
        // much: a held object is carried more evenly, and a hand's fast transports already
        // come near what its grip holds.
        let skew = |i: usize| {
            let carrying = if (4..=6).contains(&i) { 0.5 } else { 1.0 };
            carrying * draws.as_ref().map_or(0.0, |d| d.skews[i])
        };
        let turns = draws.as_ref().map_or([0.0; 2], |d| d.wrist_turns);
        let mut variation = Variation {
            approach_offset_m: [pregrasp.x - grasp.x, pregrasp.y - grasp.y],
            wrist_turn_rad: turns,
            tremor: draws.as_ref().map_or(Vec::new(), |d| d.tremor.clone()),
            ..Variation::default()
        };

        let mut b = TimelineBuilder::new(home);
        b.phase(Phase::Nothing, timing.idle_s, vec![(0.0, rest_open)]);
        let leg1 = 0.75 * timing.reaching_s;
        let t = b.clock_s;
        match &draws {
            Some(d) => curved_reach(
                &mut b,
                d,
                [home, pregrasp],
                (t, leg1),
                motion.variation.via_offset_fraction,
                &skew,
                &mut variation,
            ),
            None => b.move_to(pregrasp, t, leg1, 0.0),
        }
        b.turn(-turns[0], t, leg1, skew(2));
        b.phase(Phase::Reaching, leg1, vec![(0.0, rest_open)]);
        if let Some(pause) = timing.pause_s {
            b.phase(Phase::Nothing, pause, vec![(0.0, rest_open)]);
        }
        let leg2 = 0.25 * timing.reaching_s;
        b.move_to(first_grasp, b.clock_s, leg2, skew(3));
        b.phase(Phase::Reaching, leg2, vec![(0.0, rest_open)]);
        let regrasp = draws.as_ref().is_some_and(|d| d.regrasp);
        if regrasp {
            // Close off-centre to contact, open, re-centre, close and squeeze; the attempt
            // takes longer than one grasp.
            let duration = 1.6 * timing.grasping_s;
            let reopen = contact + 0.012;
            b.move_to(grasp, b.clock_s + 0.5 * duration, 0.12 * duration, 0.0);
            b.phase(
                Phase::Grasping,
                duration,
                vec![
                    (0.0, open),
                    (0.3, contact),
                    (0.38, contact),
                    (0.5, reopen),
                    (0.62, reopen),
                    (0.8, contact),
                    (0.9, squeeze),
                ],
            );
            variation.regrasp_offset_m = Some([first_grasp.x - grasp.x, first_grasp.y - grasp.y]);
        } else {
            b.phase(
                Phase::Grasping,
                timing.grasping_s,
                vec![(0.0, open), (0.65, contact), (0.8, squeeze)],
            );
        }
        let hold = vec![(0.0, squeeze)];
        carry(
            &mut b,
            draws.as_ref(),
            &timing,
            [lifted, above_place],
            &hold,
            &skew,
            &mut variation,
        );
        b.move_to(placed, b.clock_s, timing.placing_s, skew(6));
        b.phase(Phase::Placing, timing.placing_s, hold);
        // A gripper's release command lets go of the squeeze at once, then opens; a hand
        // relaxes its squeeze over the first part of the release (at once, the stored squeeze
        // pops a ball out sideways), then opens.
        let release = match geometry.embodiment {
            Embodiment::Robot => vec![(0.0, 0.5 * grasp_width_m), (0.7, open)],
            // Relaxing from where the squeeze stops growing, the grip force falls at once.
            Embodiment::Human => vec![
                (0.0, contact - geometry.saturation_depth_m()),
                (0.2, contact),
                (0.8, open),
            ],
        };
        b.phase(Phase::Releasing, timing.releasing_s, release);
        if geometry.embodiment == Embodiment::Human {
            // A hand lets go compliantly: each digit relaxes from where it is, so an object
            // that shifted between the digits while carried is not pushed sideways by the
            // digit that ended up further out.
            if let Some(release) = b.segments.last_mut() {
                release.yield_contact_m = Some(contact);
            }
        }
        // Withdraw straight up first (an open digit moving sideways would knock the object),
        // then back home, then wait.
        let (up, back) = (0.25 * timing.retreat_s, 0.75 * timing.retreat_s);
        b.move_to(withdrawn, b.clock_s, up, skew(7));
        b.phase(Phase::Nothing, up, vec![(0.0, rest_open)]);
        b.move_to(home, b.clock_s, 0.6 * back, 0.0);
        b.turn(turns[1], b.clock_s, 0.6 * back, 0.0);
        b.phase(Phase::Nothing, back, vec![(0.0, rest_open)]);

        Plan {
            segments: b.segments,
            timing,
            start_m: home,
            moves: b.moves,
            start_yaw_rad: grasp_yaw + turns[0],
            yaw_moves: b.yaw_moves,
            grasp_yaw_rad: grasp_yaw,
            grasp_width_m,
            variation,
        }
    }

    pub fn duration_s(&self) -> f64 {
        self.segments.last().map(Segment::end_s).unwrap_or_default()
    }

    /// Physics ticks the demonstration takes.
    pub fn tick_count(&self, dt_s: f64) -> usize {
        (self.duration_s() / dt_s).ceil() as usize
    }

    /// The scripted TCP position at `time_s`: the sub-movements plus tremor.
    pub fn position_at(&self, time_s: f64) -> Vector3<f64> {
        let mut p = path_at(self.start_m, &self.moves, time_s);
        for tremor in &self.variation.tremor {
            p[tremor.axis] += tremor.amplitude_m
                * (std::f64::consts::TAU * tremor.frequency_hz * time_s + tremor.phase_rad).sin();
        }
        p
    }

    /// The scripted TCP yaw about world z at `time_s`.
    pub fn yaw_at(&self, time_s: f64) -> f64 {
        self.start_yaw_rad
            + self
                .yaw_moves
                .iter()
                .map(|m| m.displacement * m.progress(time_s))
                .sum::<f64>()
    }

    /// The scripted TCP pose at `time_s`.
    pub fn tcp_at(&self, time_s: f64) -> Isometry3<f64> {
        Isometry3::from_parts(
            Translation3::from(self.position_at(time_s)),
            UnitQuaternion::from_axis_angle(&Vector3::z_axis(), self.yaw_at(time_s)),
        )
    }

    pub fn start_tcp(&self) -> Isometry3<f64> {
        self.tcp_at(0.0)
    }

    fn segment_at(&self, time_s: f64) -> &Segment {
        let index = self
            .segments
            .partition_point(|segment| segment.end_s() <= time_s)
            .min(self.segments.len() - 1);
        &self.segments[index]
    }

    /// The command for the physics step that ends at `time_s` and lasts `dt_s` (past the end:
    /// the final rest pose, tremor going on). The TCP target is the pose at the step's end;
    /// the digit target is held through the step, so it and the intended phase are taken at
    /// the step's midpoint.
    pub fn command_at(&self, time_s: f64, dt_s: f64) -> Command {
        let mid_time_s = time_s - 0.5 * dt_s;
        let mid = self.segment_at(mid_time_s);
        let tau = ((mid_time_s - mid.start_s) / mid.duration_s).clamp(0.0, 1.0);
        let target = mid.digit_at(tau);
        Command {
            tcp: self.tcp_at(time_s),
            digit_target_m: target,
            digit_yield_m: mid.yield_contact_m.map(|c| (c - target).max(0.0)),
            intended: mid.phase,
        }
    }
}

fn path_at(start_m: Vector3<f64>, moves: &[SubMove<Vector3<f64>>], time_s: f64) -> Vector3<f64> {
    start_m
        + moves
            .iter()
            .map(|m| m.displacement * m.progress(time_s))
            .sum::<Vector3<f64>>()
}

/// A curved reach from `home` to `pregrasp`: two overlapping sub-movements through a
/// via-point off the straight line (`via_offset_fraction` of its length), sideways or upwards
/// (never down towards the table), over `duration` seconds from `t`.
fn curved_reach(
    b: &mut TimelineBuilder,
    d: &Draws,
    [home, pregrasp]: [Vector3<f64>; 2],
    (t, duration): (f64, f64),
    via_offset_fraction: f64,
    skew: &dyn Fn(usize) -> f64,
    variation: &mut Variation,
) {
    let line = pregrasp - home;
    let side = line.cross(&Vector3::z()).try_normalize(1e-9);
    let side = side.unwrap_or_else(Vector3::x);
    let up = side.cross(&line).normalize();
    let size = line.norm() * via_offset_fraction;
    let via = home + line * d.via_along + (side * d.via_side + up * d.via_up) * size;
    let (first_end, second_start) = d.reach_split;
    b.move_to(via, t, first_end * duration, skew(0));
    b.move_to(
        pregrasp,
        t + second_start * duration,
        (1.0 - second_start) * duration,
        skew(1),
    );
    variation.via_m = Some(via.into());
    variation.hesitation = d.hesitation;
}

/// The carry after the grasp: lift to `lifted`, hold (if the timing has one), transport to
/// `above_place`; with a diagonal carry drawn (and no hold), the transport starts
/// 60 % into the lift's time and the lift goes on into the transport's first part (`overlap`
/// of it); the two keep their combined time, and the intended boundary is where the motion
/// turns more horizontal than vertical.
fn carry(
    b: &mut TimelineBuilder,
    draws: Option<&Draws>,
    timing: &Timing,
    [lifted, above_place]: [Vector3<f64>; 2],
    hold: &[(f64, f64)],
    skew: &dyn Fn(usize) -> f64,
    variation: &mut Variation,
) {
    let lift_start = b.clock_s;
    match draws {
        Some(d) if d.diagonal && timing.holding_s.is_none() => {
            let (lift, transport) = (timing.lifting_s, timing.transporting_s);
            let o = d.overlap;
            b.move_to(lifted, lift_start, lift + o * transport, skew(4));
            let transport_start = lift_start + 0.6 * lift;
            let end = lift_start + lift + transport;
            b.move_to(above_place, transport_start, end - transport_start, skew(5));
            let boundary = b.horizontal_from(transport_start, end);
            b.phase(Phase::Lifting, boundary - lift_start, hold.to_vec());
            b.phase(Phase::Transporting, end - boundary, hold.to_vec());
            variation.diagonal_overlap = Some(o);
        }
        _ => {
            b.move_to(lifted, lift_start, timing.lifting_s, skew(4));
            b.phase(Phase::Lifting, timing.lifting_s, hold.to_vec());
            if let Some(holding) = timing.holding_s {
                b.phase(Phase::Holding, holding, hold.to_vec());
            }
            b.move_to(above_place, b.clock_s, timing.transporting_s, skew(5));
            b.phase(Phase::Transporting, timing.transporting_s, hold.to_vec());
        }
    }
}

/// Builds a plan: phases back to back on `clock_s`, and sub-movements towards successive
/// goals at whatever times they are given.
struct TimelineBuilder {
    segments: Vec<Segment>,
    clock_s: f64,
    start_m: Vector3<f64>,
    goal_m: Vector3<f64>,
    moves: Vec<SubMove<Vector3<f64>>>,
    yaw_moves: Vec<SubMove<f64>>,
}

impl TimelineBuilder {
    fn new(start_m: Vector3<f64>) -> TimelineBuilder {
        TimelineBuilder {
            segments: Vec::new(),
            clock_s: 0.0,
            start_m,
            goal_m: start_m,
            moves: Vec::new(),
            yaw_moves: Vec::new(),
        }
    }

    fn phase(&mut self, phase: Phase, duration_s: f64, digit_keys: Vec<(f64, f64)>) {
        self.segments.push(Segment {
            phase,
            start_s: self.clock_s,
            duration_s,
            digit_keys,
            yield_contact_m: None,
        });
        self.clock_s += duration_s;
    }

    /// A sub-movement from the previous goal to `goal_m`.
    fn move_to(&mut self, goal_m: Vector3<f64>, start_s: f64, duration_s: f64, skew: f64) {
        self.moves.push(SubMove {
            start_s,
            duration_s,
            displacement: goal_m - self.goal_m,
            skew,
        });
        self.goal_m = goal_m;
    }

    fn turn(&mut self, delta_rad: f64, start_s: f64, duration_s: f64, skew: f64) {
        if delta_rad != 0.0 {
            self.yaw_moves.push(SubMove {
                start_s,
                duration_s,
                displacement: delta_rad,
                skew,
            });
        }
    }

    /// The first time in `[from_s, to_s]` at which the path so far moves more horizontally
    /// than vertically (1 ms resolution; `to_s` if never).
    fn horizontal_from(&self, from_s: f64, to_s: f64) -> f64 {
        let step = 1e-3;
        let steps = ((to_s - from_s) / step).ceil() as usize;
        (0..steps)
            .map(|i| from_s + i as f64 * step)
            .find(|&t| {
                let v = path_at(self.start_m, &self.moves, t + 0.5 * step)
                    - path_at(self.start_m, &self.moves, t - 0.5 * step);
                v.x.hypot(v.y) > v.z.abs()
            })
            .unwrap_or(to_s)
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
