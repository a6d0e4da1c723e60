//! `sim/trace.npy`: the per-tick physical record as a dict of column ndarrays (NumPy-readable),
//! enough to relabel an episode without simulating it again.

use super::EpisodeError;
use crate::formats::npy::{Array, ArrayData, Value};
use crate::scene::{Embodiment, RegionSpec};
use crate::synth::sim::{TickRecord, Trace, TraceContext};
use crate::vocab::phase::Phase;

fn column<const N: usize>(ticks: &[TickRecord], get: impl Fn(&TickRecord) -> [f64; N]) -> Value {
    let data: Vec<f64> = ticks.iter().flat_map(&get).collect();
    let shape = if N == 1 {
        vec![ticks.len()]
    } else {
        vec![ticks.len(), N]
    };
    Value::Array(Array::f64(shape, data))
}

fn flags<const N: usize>(ticks: &[TickRecord], get: impl Fn(&TickRecord) -> [bool; N]) -> Value {
    let data: Vec<bool> = ticks.iter().flat_map(&get).collect();
    let shape = if N == 1 {
        vec![ticks.len()]
    } else {
        vec![ticks.len(), N]
    };
    Value::Array(Array {
        shape,
        data: ArrayData::Bool(data),
    })
}

/// The trace, plus which ticks became frames, as one npy value.
pub fn trace_to_value(trace: &Trace, frame_ticks: &[usize]) -> Value {
    let ticks = &trace.ticks;
    let c = &trace.context;
    let distractors = ticks.first().map_or(0, |t| t.distractor_poses.len());
    let distractor_data: Vec<f64> = ticks
        .iter()
        .flat_map(|t| {
            t.distractor_poses
                .iter()
                .flat_map(|(p, q)| p.iter().chain(q.iter()).copied())
        })
        .collect();
    let context = Value::dict([
        ("embodiment", Value::str(c.embodiment.name())),
        ("dt_s", Value::Float(c.dt_s)),
        ("ticks_per_frame", Value::Int(c.ticks_per_frame as i64)),
        ("table_top_m", Value::Float(c.table_top_m)),
        (
            "object_rest_center_z_m",
            Value::Float(c.object_rest_center_z_m),
        ),
        (
            "object_footprint_radius_m",
            Value::Float(c.object_footprint_radius_m),
        ),
        ("max_opening_m", Value::Float(c.max_opening_m)),
        (
            "place_center_m",
            Value::Array(Array::f64(vec![2], c.place_region.center_m.to_vec())),
        ),
        (
            "place_half_extent_m",
            Value::Array(Array::f64(vec![2], c.place_region.half_extent_m.to_vec())),
        ),
    ]);
    Value::dict([
        ("context", context),
        (
            "phase_names",
            Value::List(Phase::ALL.iter().map(|p| Value::str(p.name())).collect()),
        ),
        (
            "frame_ticks",
            Value::Array(Array {
                shape: vec![frame_ticks.len()],
                data: ArrayData::I64(frame_ticks.iter().map(|&t| t as i64).collect()),
            }),
        ),
        ("time_s", column(ticks, |t| [t.time_s])),
        (
            "effector_position_m",
            column(ticks, |t| t.effector_position_m),
        ),
        (
            "effector_rotation_wxyz",
            column(ticks, |t| t.effector_rotation_wxyz),
        ),
        (
            "effector_velocity_mps",
            column(ticks, |t| t.effector_velocity_mps),
        ),
        ("aperture_m", column(ticks, |t| [t.aperture_m])),
        ("digit_openings_m", column(ticks, |t| t.digit_openings_m)),
        ("digit_target_m", column(ticks, |t| [t.digit_target_m])),
        ("digit_touch", flags(ticks, |t| t.digit_touch)),
        ("grip_force_n", column(ticks, |t| [t.grip_force_n])),
        ("object_position_m", column(ticks, |t| t.object_position_m)),
        (
            "object_rotation_wxyz",
            column(ticks, |t| t.object_rotation_wxyz),
        ),
        (
            "object_velocity_mps",
            column(ticks, |t| t.object_velocity_mps),
        ),
        (
            "object_angular_velocity_radps",
            column(ticks, |t| t.object_angular_velocity_radps),
        ),
        ("object_on_table", flags(ticks, |t| [t.object_on_table])),
        (
            "object_on_distractor",
            flags(ticks, |t| [t.object_on_distractor]),
        ),
        (
            "distractor_poses",
            Value::Array(Array::f64(
                vec![ticks.len(), distractors, 7],
                distractor_data,
            )),
        ),
        (
            "intended",
            Value::Array(Array {
                shape: vec![ticks.len()],
                data: ArrayData::I64(ticks.iter().map(|t| t.intended.index() as i64).collect()),
            }),
        ),
    ])
}

struct Columns<'a> {
    value: &'a Value,
    file: &'a str,
    ticks: usize,
}

impl<'a> Columns<'a> {
    fn bad(&self, field: &str, what: &str) -> EpisodeError {
        EpisodeError::Invalid {
            path: self.file.to_string(),
            field: field.to_string(),
            expected: what.to_string(),
        }
    }

    fn array(&self, name: &str) -> Result<&'a Array, EpisodeError> {
        self.value
            .get(name)
            .and_then(Value::as_array)
            .ok_or_else(|| self.bad(name, "an ndarray"))
    }

    fn f64s(&self, name: &str, width: usize) -> Result<Vec<f64>, EpisodeError> {
        let array = self.array(name)?;
        let data = array
            .data
            .to_f64()
            .ok_or_else(|| self.bad(name, "a numeric array"))?;
        if data.len() != self.ticks * width {
            return Err(self.bad(
                name,
                &format!(
                    "{} values ({} ticks x {width})",
                    self.ticks * width,
                    self.ticks
                ),
            ));
        }
        Ok(data)
    }

    fn bools(&self, name: &str, width: usize) -> Result<Vec<bool>, EpisodeError> {
        match &self.array(name)?.data {
            ArrayData::Bool(v) if v.len() == self.ticks * width => Ok(v.clone()),
            _ => Err(self.bad(name, &format!("{} booleans", self.ticks * width))),
        }
    }

    fn context_f64(&self, name: &str) -> Result<f64, EpisodeError> {
        self.value
            .get("context")
            .and_then(|c| c.get(name))
            .and_then(Value::as_f64)
            .ok_or_else(|| self.bad(&format!("context.{name}"), "a number"))
    }

    fn context_pair(&self, name: &str) -> Result<[f64; 2], EpisodeError> {
        let data = self
            .value
            .get("context")
            .and_then(|c| c.get(name))
            .and_then(Value::as_array)
            .and_then(|a| a.data.to_f64());
        match data.as_deref() {
            Some([a, b]) => Ok([*a, *b]),
            _ => Err(self.bad(&format!("context.{name}"), "two numbers")),
        }
    }
}

fn take<const N: usize>(data: &[f64], i: usize) -> [f64; N] {
    std::array::from_fn(|k| data[i * N + k])
}

/// Reads a trace (and its frame ticks) back; `file` names the source in errors.
pub fn trace_from_value(value: &Value, file: &str) -> Result<(Trace, Vec<usize>), EpisodeError> {
    let ticks_count = value
        .get("time_s")
        .and_then(Value::as_array)
        .map(|a| a.data.len())
        .unwrap_or(0);
    let c = Columns {
        value,
        file,
        ticks: ticks_count,
    };
    let embodiment = match value.get("context").and_then(|ctx| ctx.get("embodiment")) {
        Some(Value::Str(s)) if s == "robot" => Embodiment::Robot,
        Some(Value::Str(s)) if s == "human" => Embodiment::Human,
        _ => return Err(c.bad("context.embodiment", "\"robot\" or \"human\"")),
    };
    let context = TraceContext {
        embodiment,
        dt_s: c.context_f64("dt_s")?,
        ticks_per_frame: c.context_f64("ticks_per_frame")? as usize,
        table_top_m: c.context_f64("table_top_m")?,
        object_rest_center_z_m: c.context_f64("object_rest_center_z_m")?,
        object_footprint_radius_m: c.context_f64("object_footprint_radius_m")?,
        max_opening_m: c.context_f64("max_opening_m")?,
        place_region: RegionSpec {
            center_m: c.context_pair("place_center_m")?,
            half_extent_m: c.context_pair("place_half_extent_m")?,
        },
    };
    let time = c.f64s("time_s", 1)?;
    let effector_position = c.f64s("effector_position_m", 3)?;
    let effector_rotation = c.f64s("effector_rotation_wxyz", 4)?;
    let effector_velocity = c.f64s("effector_velocity_mps", 3)?;
    let aperture = c.f64s("aperture_m", 1)?;
    let openings = c.f64s("digit_openings_m", 2)?;
    let target = c.f64s("digit_target_m", 1)?;
    let touch = c.bools("digit_touch", 2)?;
    let grip = c.f64s("grip_force_n", 1)?;
    let object_position = c.f64s("object_position_m", 3)?;
    let object_rotation = c.f64s("object_rotation_wxyz", 4)?;
    let object_velocity = c.f64s("object_velocity_mps", 3)?;
    let object_angular = c.f64s("object_angular_velocity_radps", 3)?;
    let on_table = c.bools("object_on_table", 1)?;
    let on_distractor = c.bools("object_on_distractor", 1)?;
    let distractors = c.array("distractor_poses")?;
    let distractor_count = distractors.shape.get(1).copied().unwrap_or(0);
    let distractor_data = c.f64s("distractor_poses", distractor_count * 7)?;
    let intended = c.f64s("intended", 1)?;
    let ticks = (0..ticks_count)
        .map(|i| {
            Ok(TickRecord {
                time_s: time[i],
                effector_position_m: take(&effector_position, i),
                effector_rotation_wxyz: take(&effector_rotation, i),
                effector_velocity_mps: take(&effector_velocity, i),
                aperture_m: aperture[i],
                digit_openings_m: take(&openings, i),
                digit_target_m: target[i],
                digit_touch: [touch[2 * i], touch[2 * i + 1]],
                grip_force_n: grip[i],
                object_position_m: take(&object_position, i),
                object_rotation_wxyz: take(&object_rotation, i),
                object_velocity_mps: take(&object_velocity, i),
                object_angular_velocity_radps: take(&object_angular, i),
                object_on_table: on_table[i],
                object_on_distractor: on_distractor[i],
                distractor_poses: (0..distractor_count)
                    .map(|d| {
                        let base = (i * distractor_count + d) * 7;
                        let pose = &distractor_data[base..base + 7];
                        (
                            [pose[0], pose[1], pose[2]],
                            [pose[3], pose[4], pose[5], pose[6]],
                        )
                    })
                    .collect(),
                intended: Phase::from_index(intended[i] as usize)
                    .ok_or_else(|| c.bad("intended", "phase indices 0..7"))?,
            })
        })
        .collect::<Result<Vec<_>, EpisodeError>>()?;
    let frame_ticks = match &c.array("frame_ticks")?.data {
        ArrayData::I64(v) => v
            .iter()
            .map(|&t| t as usize)
            .filter(|&t| t < ticks_count)
            .collect(),
        _ => return Err(c.bad("frame_ticks", "int64 tick indices")),
    };
    Ok((Trace { context, ticks }, frame_ticks))
}
