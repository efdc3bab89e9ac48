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
    /// `c·(e^c − 1)/(e − 1)` of the linear `c` (openpi's `get_prefix_weights`): the paper's
    /// default.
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
                // Divided by e − 1 (so c = 1 stays 1), not e^e − 1.
                Schedule::Exp => c * c.exp_m1() / (std::f64::consts::E - 1.0),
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
        // c·(e^c − 1)/(e − 1) at c = 0.8, 0.6, 0.4, 0.2, worked out by hand (Python's math.expm1).
        let exp = prefix_weights(Schedule::Exp, 2, 6, 8);
        let want = [1.0, 1.0, 0.5705890189580984, 0.2870723952639777, 0.1144922071561075, 0.02577024961716831, 0.0, 0.0];
        assert!(exp.iter().zip(want).all(|(a, b)| (a - b).abs() < 1e-12), "{exp:?}");
        assert_eq!(prefix_weights(Schedule::Zeros, 2, 6, 8), [1.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]);
        assert_eq!(prefix_weights(Schedule::Ones, 2, 6, 8), [1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.0, 0.0]);
        assert!(["zeros", "ones", "linear", "exp"].iter().all(|n| Schedule::parse(n).map(Schedule::name) == Some(*n)));
    }

    /// `lerobot.policies.rtc` 0.4.4 (PyPI), `RTCProcessor.get_prefix_weights(start, end,
    /// total)` for each schedule, printed in float32 to 7 digits (trailing zeros left off);
    /// CI has no lerobot, so its numbers are committed here.
    #[test]
    fn weights_agree_with_lerobot_0_4_4() {
        #[rustfmt::skip]
        let lerobot: &[(Schedule, usize, usize, usize, &[f64])] = &[
            (Schedule::Zeros, 3, 3, 8, &[1.0, 1.0, 1.0]),
            (Schedule::Zeros, 0, 4, 6, &[]),
            (Schedule::Zeros, 4, 9, 9, &[1.0, 1.0, 1.0, 1.0]),
            (Schedule::Ones, 3, 3, 8, &[1.0, 1.0, 1.0]),
            (Schedule::Ones, 0, 4, 6, &[1.0, 1.0, 1.0, 1.0]),
            (Schedule::Ones, 4, 9, 9, &[1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0]),
            (Schedule::Linear, 3, 3, 8, &[1.0, 1.0, 1.0]),
            (Schedule::Linear, 0, 4, 6, &[0.8, 0.6, 0.4, 0.2]),
            (Schedule::Linear, 4, 9, 9, &[1.0, 1.0, 1.0, 1.0, 0.8333333, 0.6666666, 0.5, 0.3333333, 0.1666667]),
            (Schedule::Linear, 5, 25, 50, &[1.0, 1.0, 1.0, 1.0, 1.0, 0.952381, 0.9047619, 0.8571429, 0.8095238, 0.7619048, 0.7142857, 0.6666667, 0.6190476, 0.5714285, 0.5238095, 0.4761905, 0.4285714, 0.3809524, 0.3333333, 0.2857143, 0.2380952, 0.1904762, 0.1428571, 0.0952381, 0.04761905]),
            (Schedule::Exp, 3, 3, 8, &[1.0, 1.0, 1.0]),
            (Schedule::Exp, 0, 4, 6, &[0.570589, 0.2870724, 0.1144922, 0.02577025]),
            (Schedule::Exp, 4, 9, 9, &[1.0, 1.0, 1.0, 1.0, 0.630948, 0.367706, 0.1887703, 0.07674575, 0.01759126]),
            (Schedule::Exp, 5, 25, 50, &[1.0, 1.0, 1.0, 1.0, 1.0, 0.8823174, 0.7747363, 0.676632, 0.5874152, 0.5065317, 0.4334592, 0.3677061, 0.3088096, 0.2563341, 0.2098697, 0.1690309, 0.1334547, 0.1027999, 0.07674575, 0.05499052, 0.03725067, 0.02325973, 0.01276732, 0.005538241, 0.001351601]),
        ];
        for &(schedule, start, end, total, head) in lerobot {
            let ours = prefix_weights(schedule, start, end, total);
            let want = head.iter().copied().chain(std::iter::repeat(0.0)).take(total);
            assert!(ours.iter().zip(want).all(|(a, b)| (a - b).abs() < 1e-6), "{schedule:?} ({start}, {end}, {total}): {ours:?} vs {head:?}");
        }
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
