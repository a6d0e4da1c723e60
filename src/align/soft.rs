//! The differentiable alignment score for joint training: on a common timeline
//! [(human frame, robot frame)], S_soft = mean over t of sum_c P_H(c | t) P_R(c | t) with
//! P = softmax(logits). Its gradient raises both branches' probability of the class the other
//! branch favours.

use candle_core::{D, Tensor};

use crate::model::ModelError;

/// S_soft of human logits (Th, C) and robot logits (Tr, C) on `timeline`; a scalar tensor
/// with gradients to both.
pub fn soft_alignment(
    human_logits: &Tensor,
    robot_logits: &Tensor,
    timeline: &[(usize, usize)],
) -> Result<Tensor, ModelError> {
    let (th, c) = human_logits.dims2()?;
    let (tr, c_r) = robot_logits.dims2()?;
    if c != c_r || timeline.is_empty() {
        return Err(ModelError::Input(format!(
            "alignment needs logits with the same classes and a non-empty timeline (human \
             {:?}, robot {:?}, {} steps)",
            human_logits.dims(),
            robot_logits.dims(),
            timeline.len()
        )));
    }
    if let Some(&(i, j)) = timeline.iter().find(|&&(i, j)| i >= th || j >= tr) {
        return Err(ModelError::Input(format!(
            "timeline step ({i}, {j}) is outside the sequences ({th} human, {tr} robot frames)"
        )));
    }
    let device = human_logits.device();
    let hi: Vec<u32> = timeline.iter().map(|&(i, _)| i as u32).collect();
    let ri: Vec<u32> = timeline.iter().map(|&(_, j)| j as u32).collect();
    // candle_nn's fused softmax_last_dim has no backward; `softmax` is composed of
    // differentiable ops.
    let ph = candle_nn::ops::softmax(
        &human_logits.index_select(&Tensor::new(hi.as_slice(), device)?, 0)?,
        D::Minus1,
    )?;
    let pr = candle_nn::ops::softmax(
        &robot_logits.index_select(&Tensor::new(ri.as_slice(), device)?, 0)?,
        D::Minus1,
    )?;
    Ok((ph * pr)?.sum(D::Minus1)?.mean_all()?)
}
