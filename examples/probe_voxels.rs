use alignsim::data::index::IndexOptions;
use alignsim::data::{RobotInputs, SampleIndex};
fn main() {
    let index = SampleIndex::build(
        &["/work/data/pp200".into()],
        &IndexOptions {
            embodiments: vec![alignsim::Embodiment::Robot],
            ..Default::default()
        },
    )
    .unwrap();
    let inputs = RobotInputs::default();
    let e0: Vec<_> = index
        .samples
        .iter()
        .filter(|s| s.episode == 0)
        .copied()
        .collect();
    for s in e0.iter().step_by(25) {
        let b = inputs.batch(&index, &[*s]).unwrap();
        let occ: Vec<&[f32]> = b.values.chunks(10).filter(|t| t[9] > 0.0).collect();
        let zmin = occ.iter().map(|t| t[2]).fold(9.0f32, f32::min);
        let hi: usize = occ.iter().filter(|t| t[2] < 0.95).count();
        println!(
            "frame {} {:?}: occupied {} ; min z {:.3}; cells with z<0.95: {}",
            s.frame,
            s.label,
            occ.len(),
            zmin,
            hi
        );
    }
}
