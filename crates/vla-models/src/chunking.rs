//! Joining a new action chunk to the one the robot is executing (real-time chunking, Black,
//! Galliker & Levine 2025): the first `d` actions, whose time passes while the chunk is
//! computed, are frozen to the committed ones; the rest of the overlap is blended by a
//! per-step weight `W` that decays from 1 to 0 at the execution horizon `s`.
//!
//! The same `W` serves the cross-fade of deterministic heads (weight of the previous chunk)
//! and the RTC guidance of the flow-matching head (weight of the inpainting error).

use serde::{Deserialize, Serialize};

/// How `W` decays over the overlap `[d, s)` (openpi's `get_prefix_weights`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Schedule {
    /// 1 on the frozen steps only: plain switching after the frozen prefix.
    Zeros,
    /// 1 up to `s`: the previous chunk is kept until the horizon, then a hard switch.
    Ones,
    Linear,
    /// `c·(e^c − 1)/(e − 1)` of the linear `c`: the paper's default.
    #[default]
    Exp,
}

impl Schedule {
    pub const NAMES: &'static str = "zeros, ones, linear, exp";

    pub fn parse(s: &str) -> Option<Self> {
        match s {
            "zeros" => Some(Schedule::Zeros),
            "ones" => Some(Schedule::Ones),
            "linear" => Some(Schedule::Linear),
            "exp" => Some(Schedule::Exp),
            _ => None,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Schedule::Zeros => "zeros",
            Schedule::Ones => "ones",
            Schedule::Linear => "linear",
            Schedule::Exp => "exp",
        }
    }
}

/// `W_i` for `i` in `0..total`: 1 for `i < frozen`, decaying over `[frozen, end)` as
/// `c_i = (end − i) / (end − frozen + 1)` (then shaped by the schedule), 0 from `end` on.
pub fn prefix_weights(schedule: Schedule, frozen: usize, end: usize, total: usize) -> Vec<f64> {
    let frozen = frozen.min(end);
    (0..total)
        .map(|i| {
            if i >= end {
                return 0.0;
            }
            if i < frozen {
                return 1.0;
            }
            let c = (end - i) as f64 / (end - frozen + 1) as f64;
            match schedule {
                Schedule::Zeros => 0.0,
                Schedule::Ones => 1.0,
                Schedule::Linear => c,
                Schedule::Exp => c * c.exp_m1() / std::f64::consts::E.exp_m1(),
            }
        })
        .collect()
}

/// A request's RTC guidance, as the server hands it to a flow-matching policy: the committed
/// actions (un-normalized, the robot's dims, row 0 = the observation's step) and the knobs.
#[derive(Clone, Debug, PartialEq)]
pub struct GuideRequest {
    pub prev: Vec<Vec<f64>>,
    /// d: the steps whose time passes while the chunk is computed (weight 1).
    pub delay: usize,
    pub schedule: Schedule,
    /// s: where the weight reaches 0; `None` = the end of `prev`.
    pub execution_horizon: Option<usize>,
    /// β: the cap on the guidance weight.
    pub max_guidance: f32,
}

/// A joined chunk and what was done to it.
#[derive(Clone, Debug, PartialEq)]
pub struct Joined {
    pub actions: Vec<Vec<f64>>,
    /// Rows `0..frozen` are the committed actions, copied exactly.
    pub frozen: usize,
    /// Rows after the frozen ones that mix in the previous chunk.
    pub blended: usize,
}

/// Joins `new` (one row per step from the observation's step on) to `prev` (the committed
/// actions for the same steps, as far as the previous chunk reaches): rows `< d` are `prev`'s,
/// rows in `[d, s)` are `W·prev + (1 − W)·new`, the rest `new`'s. `s` defaults to the end of
/// the overlap and is cut to it. A frozen row is a copy, never arithmetic, so the robot's
/// executed actions and the answer's frozen rows are bit-equal.
pub fn cross_fade(new: &[Vec<f64>], prev: &[Vec<f64>], delay: usize, schedule: Schedule, horizon: Option<usize>) -> Joined {
    let overlap = prev.len().min(new.len());
    let frozen = delay.min(overlap);
    let end = horizon.unwrap_or(overlap).clamp(frozen, overlap);
    let w = prefix_weights(schedule, frozen, end, new.len());
    let mut blended = 0;
    let actions = new
        .iter()
        .enumerate()
        .map(|(i, row)| match (i < frozen, w[i] > 0.0) {
            (true, _) => prev[i].clone(),
            (false, true) => {
                blended += 1;
                row.iter().zip(&prev[i]).map(|(n, p)| w[i] * p + (1.0 - w[i]) * n).collect()
            }
            (false, false) => row.clone(),
        })
        .collect();
    Joined { actions, frozen, blended }
}

/// The largest absolute change of any action value between consecutive rows: the jump a
/// robot sees (simulated robot tests and the benchmark figures).
pub fn max_jump(executed: &[Vec<f64>]) -> f64 {
    executed.windows(2).flat_map(|w| w[0].iter().zip(&w[1]).map(|(a, b)| (a - b).abs())).fold(0.0, f64::max)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn weights_follow_the_pinned_schedules() {
        // d = 2, s = 6, H = 8: c = (6 − i)/5 on [2, 6).
        let lin = prefix_weights(Schedule::Linear, 2, 6, 8);
        let want = [1.0, 1.0, 0.8, 0.6, 0.4, 0.2, 0.0, 0.0];
        assert!(lin.iter().zip(want).all(|(a, b)| (a - b).abs() < 1e-12), "{lin:?}");
        let exp = prefix_weights(Schedule::Exp, 2, 6, 8);
        let c: f64 = 0.8;
        assert!((exp[2] - c * c.exp_m1() / std::f64::consts::E.exp_m1()).abs() < 1e-12 && exp[1] == 1.0 && exp[6] == 0.0);
        assert_eq!(prefix_weights(Schedule::Zeros, 2, 6, 8), [1.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]);
        assert_eq!(prefix_weights(Schedule::Ones, 2, 6, 8), [1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.0, 0.0]);
        assert!(["zeros", "ones", "linear", "exp"].iter().all(|n| Schedule::parse(n).map(Schedule::name) == Some(*n)));
    }

    #[test]
    fn cross_fade_freezes_exactly_and_blends_the_overlap() {
        let new: Vec<Vec<f64>> = (0..6).map(|i| vec![10.0 + i as f64]).collect();
        let prev: Vec<Vec<f64>> = (0..4).map(|i| vec![0.1 * i as f64]).collect();
        let j = cross_fade(&new, &prev, 2, Schedule::Linear, None);
        assert_eq!((j.frozen, j.blended), (2, 2));
        assert_eq!(&j.actions[..2], &prev[..2]);
        // c = (4 − 2)/3 at row 2, 1/3 at row 3.
        assert!((j.actions[2][0] - (2.0 / 3.0 * 0.2 + 1.0 / 3.0 * 12.0)).abs() < 1e-12);
        assert_eq!(&j.actions[4..], &new[4..]);
        let plain = cross_fade(&new, &prev, 2, Schedule::Zeros, None);
        assert_eq!((plain.blended, &plain.actions[2..]), (0, &new[2..]));
        let none = cross_fade(&new, &[], 3, Schedule::Exp, Some(5));
        assert_eq!((none.frozen, none.blended, none.actions), (0, 0, new));
    }

    #[test]
    fn the_jump_is_the_largest_step_change() {
        assert_eq!(max_jump(&[vec![0.0, 1.0], vec![0.5, 1.0], vec![0.5, -1.0]]), 2.0);
        assert_eq!(max_jump(&[vec![1.0]]), 0.0);
    }
}
