//! Action safety: the one place every answer passes before it is sent, whatever the family.
//! An action chunk leaves the server only if it has the declared shape, every value is
//! finite, and every value lies inside the bounds the checkpoint's statistics declare
//! (`PolicyInfo::action_low/action_high`). Out-of-bounds values are clipped and counted, or
//! the whole chunk is refused, per model (`action_safety` in the config). Non-finite values
//! and malformed chunks are always refused: there is no safe value to clip a NaN to.

use vla_models::policies::PolicyInfo;

pub use crate::config::ActionSafety;
use crate::error::{ServeError, ServeResult};

/// Checks the declared bounds themselves: one finite `low <= high` pair per action dimension.
/// A model without usable bounds cannot be served.
pub fn check_bounds(info: &PolicyInfo) -> Result<(), String> {
    let (lo, hi) = (&info.action_low, &info.action_high);
    if lo.len() != info.action_dim || hi.len() != info.action_dim {
        return Err(format!("declared action bounds have {} low and {} high values for {} action dimensions", lo.len(), hi.len(), info.action_dim));
    }
    match lo.iter().zip(hi).position(|(l, h)| !(l.is_finite() && h.is_finite() && l <= h)) {
        Some(d) => Err(format!("declared action bounds of dimension {d} are not finite with low <= high: [{}, {}]", lo[d], hi[d])),
        None => Ok(()),
    }
}

/// Makes `actions` safe to send under `policy`, or refuses; returns how many values were
/// clipped.
pub fn enforce(policy: ActionSafety, info: &PolicyInfo, actions: &mut [Vec<f64>]) -> ServeResult<usize> {
    let refuse = |msg: String| ServeError { field: Some("actions".into()), ..ServeError::internal(format!("{msg}; nothing is sent")) };
    check_bounds(info).map_err(refuse)?;
    if actions.len() != info.horizon || actions.iter().any(|r| r.len() != info.action_dim) {
        let shape: Vec<usize> = actions.iter().map(Vec::len).collect();
        return Err(refuse(format!("the model returned rows of {shape:?} values, not {} rows of {}", info.horizon, info.action_dim)));
    }
    let at = |t: usize, d: usize| format!("actions[{t}][{d}]");
    for (t, row) in actions.iter().enumerate() {
        if let Some(d) = row.iter().position(|v| !v.is_finite()) {
            return Err(refuse(format!("the model produced a non-finite action: {} = {}", at(t, d), row[d])));
        }
    }
    let mut clipped = 0;
    for (t, row) in actions.iter_mut().enumerate() {
        for (d, v) in row.iter_mut().enumerate() {
            let (lo, hi) = (info.action_low[d], info.action_high[d]);
            if (lo..=hi).contains(v) {
                continue;
            }
            if policy == ActionSafety::Refuse {
                return Err(refuse(format!("{} = {v} is outside the declared bounds [{lo}, {hi}] (action_safety = \"refuse\")", at(t, d))));
            }
            *v = v.clamp(lo, hi);
            clipped += 1;
        }
    }
    Ok(clipped)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::error::Code;
    use serde::Deserialize;

    fn info() -> PolicyInfo {
        PolicyInfo {
            family: "openvla-oft".into(),
            cameras: vec!["primary".into()],
            min_images: None,
            image_size: 224,
            proprio_dim: None,
            action_dim: 2,
            horizon: 2,
            num_layers: 1,
            default_uaor: None,
            action_low: vec![-1.0, 0.0],
            action_high: vec![1.0, 0.5],
            sampling: None,
        }
    }

    #[test]
    fn in_bounds_actions_pass_unchanged() -> ServeResult<()> {
        let mut a = vec![vec![-1.0, 0.0], vec![1.0, 0.5]];
        assert_eq!(enforce(ActionSafety::Refuse, &info(), &mut a)?, 0);
        assert_eq!(a, vec![vec![-1.0, 0.0], vec![1.0, 0.5]]);
        Ok(())
    }

    #[test]
    fn clip_clamps_and_counts() -> ServeResult<()> {
        let mut a = vec![vec![-3.0, 0.2], vec![1e30, 0.7]];
        assert_eq!(enforce(ActionSafety::Clip, &info(), &mut a)?, 3);
        assert_eq!(a, vec![vec![-1.0, 0.2], vec![1.0, 0.5]]);
        Ok(())
    }

    #[test]
    fn refuse_names_the_value_and_its_bounds() {
        let mut a = vec![vec![0.0, 0.2], vec![0.0, 0.7]];
        let e = enforce(ActionSafety::Refuse, &info(), &mut a).err();
        let msg = e.as_ref().map(|e| e.to_string()).unwrap_or_default();
        assert_eq!(e.map(|e| e.code), Some(Code::Internal));
        assert!(msg.contains("actions[1][1] = 0.7") && msg.contains("[0, 0.5]") && msg.contains("nothing is sent"), "{msg}");
    }

    #[test]
    fn non_finite_is_refused_even_when_clipping() {
        for bad in [f64::NAN, f64::INFINITY, f64::NEG_INFINITY] {
            let mut a = vec![vec![0.0, 0.2], vec![bad, 0.1]];
            let msg = enforce(ActionSafety::Clip, &info(), &mut a).err().map(|e| e.to_string()).unwrap_or_default();
            assert!(msg.contains("non-finite") && msg.contains("actions[1][0]"), "{msg}");
        }
    }

    #[test]
    fn wrong_shape_and_bad_bounds_are_refused() {
        let mut short = vec![vec![0.0, 0.2]];
        assert!(enforce(ActionSafety::Clip, &info(), &mut short).is_err());
        let mut ragged = vec![vec![0.0, 0.2], vec![0.0]];
        assert!(enforce(ActionSafety::Clip, &info(), &mut ragged).is_err());
        let mut i = info();
        i.action_high[0] = f64::NAN;
        assert!(check_bounds(&i).is_err());
        assert!(enforce(ActionSafety::Clip, &i, &mut [vec![0.0, 0.2], vec![0.0, 0.2]]).is_err());
        let mut i = info();
        i.action_low.pop();
        assert!(check_bounds(&i).is_err());
    }

    #[test]
    fn config_spells_the_policy_in_lowercase() {
        #[derive(Deserialize)]
        struct W {
            s: ActionSafety,
        }
        let w: Result<W, _> = serde_json::from_str(r#"{"s": "refuse"}"#);
        assert_eq!(w.ok().map(|w| w.s), Some(ActionSafety::Refuse));
        assert!(serde_json::from_str::<W>(r#"{"s": "off"}"#).is_err());
    }
}
