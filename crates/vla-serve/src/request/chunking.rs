//! A request's action-timeline knobs (issue 22): the control step it was captured at, the
//! inference delay `d` (stated, or estimated from the server's latency and the control rate),
//! the committed actions it must join, and how: a cross-fade for deterministic heads, RTC
//! guidance for the flow-matching head. Wire-neutral; each bad knob names its field.

use serde::Deserialize;
use vla_models::chunking::Schedule;
use vla_models::policies::PolicyInfo;

use crate::error::{ServeError, ServeResult};

/// The family whose head takes RTC guidance (the flow-matching sampler).
const RTC_FAMILY: &str = "pi0";

/// `[models.chunking]`: how a model's streams join chunks.
#[derive(Clone, Copy, Debug, Default, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ChunkingConfig {
    /// Control steps per second, to turn the server's latency into `d` when a frame does not
    /// state it; absent = streams join only when a frame asks.
    pub control_hz: Option<f64>,
    /// The cross-fade over the overlap (default `linear`).
    pub crossfade: Option<Schedule>,
    /// Step where the cross-fade reaches 0 (default: the end of the previous chunk).
    pub execution_horizon: Option<usize>,
}

/// A request's `crossfade`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CrossfadeOverrides {
    pub schedule: Option<Schedule>,
    pub execution_horizon: Option<usize>,
}

/// `[models.rtc]` and a request's `rtc` (π0): guidance toward the committed actions.
#[derive(Clone, Copy, Debug, Default, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RtcOverrides {
    /// Default true once `rtc` is given; false turns a configured RTC off for one request.
    pub enabled: Option<bool>,
    pub schedule: Option<Schedule>,
    /// β, the cap on the guidance weight (default 5).
    pub max_guidance: Option<f32>,
    /// s: where W reaches 0 (default: the end of the previous chunk).
    pub execution_horizon: Option<usize>,
}

/// The timeline knobs of one request, as the client sent them.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct TimelineInput {
    /// The control step the observation was captured at.
    pub timestep: Option<u64>,
    pub delay_steps: Option<u32>,
    pub control_hz: Option<f64>,
    /// Stateless clients: the not-yet-executed rest of the last chunk, row 0 = this step.
    pub prev_actions: Option<Vec<Vec<f64>>>,
    pub crossfade: Option<CrossfadeOverrides>,
    pub rtc: Option<RtcOverrides>,
}

impl TimelineInput {
    fn asks(&self) -> bool {
        self.delay_steps.is_some() || self.control_hz.is_some() || self.prev_actions.is_some() || self.crossfade.is_some() || self.rtc.is_some()
    }
}

/// The resolved RTC knobs.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RtcSettings {
    pub schedule: Schedule,
    pub max_guidance: f32,
    /// `None` = the end of the overlap.
    pub execution_horizon: Option<usize>,
}

/// How the new chunk joins the committed one.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Method {
    /// No join asked: the chunk as the model gave it.
    Plain,
    Crossfade {
        schedule: Schedule,
        execution_horizon: Option<usize>,
    },
    Rtc(RtcSettings),
}

impl Method {
    pub fn name(&self) -> &'static str {
        match self {
            Method::Plain => "none",
            Method::Crossfade { .. } => "crossfade",
            Method::Rtc(_) => "rtc",
        }
    }
}

/// What a request's timeline knobs resolve to.
#[derive(Clone, Debug, PartialEq)]
pub struct JoinPlan {
    pub start_timestep: u64,
    pub delay: usize,
    pub delay_estimated: bool,
    /// The committed actions from the observation's step on; empty = nothing to join.
    pub prev: Vec<Vec<f64>>,
    pub method: Method,
}

/// A model's join defaults, from its config.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct JoinDefaults {
    pub chunking: ChunkingConfig,
    pub rtc: Option<RtcOverrides>,
}

/// A model's configured join checked against its head once loaded: RTC needs a
/// flow-matching sampler, and a horizon must fit the chunk.
pub fn check_defaults(defaults: &JoinDefaults, info: &PolicyInfo) -> Result<(), String> {
    if defaults.rtc.is_some_and(|r| r.enabled != Some(false)) && info.family != RTC_FAMILY {
        return Err(format!("`rtc` is configured, but a {} model has no flow-matching sampler to guide (use `[models.chunking]`)", info.family));
    }
    let horizons =
        [(defaults.chunking.execution_horizon, "chunking.execution_horizon"), (defaults.rtc.and_then(|r| r.execution_horizon), "rtc.execution_horizon")];
    horizons.iter().try_for_each(|(s, field)| check_horizon(*s, info.horizon, field).map_err(|e| format!("`{field}`: {}", e.message)))
}

/// Resolves `knobs` for `info`'s model. `committed` is what the stream remembers for this
/// step (REST's `prev_actions` take precedence); `latency_s` the running latency.
pub fn plan(knobs: &TimelineInput, info: &PolicyInfo, defaults: &JoinDefaults, committed: Vec<Vec<f64>>, latency_s: Option<f64>) -> ServeResult<JoinPlan> {
    let start_timestep = knobs.timestep.unwrap_or(0);
    let rtc = rtc_settings(knobs.rtc, defaults.rtc, info)?;
    if !knobs.asks() && defaults.chunking.control_hz.is_none() && rtc.is_none() {
        return Ok(JoinPlan { start_timestep, delay: 0, delay_estimated: false, prev: vec![], method: Method::Plain });
    }
    let (delay, delay_estimated) = delay(knobs, defaults, info.horizon, latency_s)?;
    let prev = match &knobs.prev_actions {
        Some(rows) => check_prev(rows, info)?,
        None => committed,
    };
    let method = match rtc {
        Some(r) => Method::Rtc(r),
        None => crossfade(knobs.crossfade.unwrap_or_default(), &defaults.chunking, info.horizon)?,
    };
    Ok(JoinPlan { start_timestep, delay, delay_estimated, prev, method })
}

/// `d`: stated, or the running latency in control steps (rounded up: an action is due at the
/// start of its step). A stream with no latency measured yet estimates 0.
fn delay(knobs: &TimelineInput, defaults: &JoinDefaults, horizon: usize, latency_s: Option<f64>) -> ServeResult<(usize, bool)> {
    if let Some(d) = knobs.delay_steps {
        if d as usize >= horizon {
            return Err(ServeError::invalid("delay_steps", format!("{d} must be smaller than the chunk's horizon {horizon}")));
        }
        return Ok((d as usize, false));
    }
    if let Some(hz) = knobs.control_hz.filter(|hz| !hz.is_finite() || *hz <= 0.0) {
        return Err(ServeError::invalid("control_hz", format!("must be finite and > 0, got {hz}")));
    }
    let Some(hz) = knobs.control_hz.or(defaults.chunking.control_hz) else { return Ok((0, false)) };
    let steps = latency_s.map_or(0.0, |s| (s * hz).ceil());
    Ok(((steps as usize).min(horizon - 1), true))
}

/// REST's `prev_actions`: rows of the model's action width, at most a horizon, finite.
fn check_prev(rows: &[Vec<f64>], info: &PolicyInfo) -> ServeResult<Vec<Vec<f64>>> {
    if rows.len() > info.horizon {
        return Err(ServeError::invalid("prev_actions", format!("{} rows; at most the horizon {}", rows.len(), info.horizon)));
    }
    for (i, row) in rows.iter().enumerate() {
        if row.len() != info.action_dim {
            return Err(ServeError::invalid(format!("prev_actions[{i}]"), format!("expected {} values (the action dim), got {}", info.action_dim, row.len())));
        }
        // The joined chunk blends these in after the safety gate: they must pass it themselves.
        let outside =
            |j: usize, v: f64| !v.is_finite() || info.action_low.get(j).is_some_and(|lo| v < *lo) || info.action_high.get(j).is_some_and(|hi| v > *hi);
        if let Some(j) = (0..row.len()).find(|&j| outside(j, row[j])) {
            return Err(ServeError::invalid(
                format!("prev_actions[{i}][{j}]"),
                "must be finite and inside the model's declared bounds (action_low, action_high)",
            ));
        }
    }
    Ok(rows.to_vec())
}

fn crossfade(o: CrossfadeOverrides, cfg: &ChunkingConfig, horizon: usize) -> ServeResult<Method> {
    let execution_horizon = o.execution_horizon.or(cfg.execution_horizon);
    check_horizon(execution_horizon, horizon, "crossfade.execution_horizon")?;
    Ok(Method::Crossfade { schedule: o.schedule.or(cfg.crossfade).unwrap_or(Schedule::Linear), execution_horizon })
}

fn check_horizon(s: Option<usize>, horizon: usize, field: &str) -> ServeResult<()> {
    match s {
        Some(s) if s == 0 || s > horizon => Err(ServeError::invalid(field, format!("{s} is outside 1..={horizon} (the chunk's horizon)"))),
        _ => Ok(()),
    }
}

/// The request's `rtc` over the model's: `None` = no guidance. Refused on heads without a
/// flow-matching sampler.
fn rtc_settings(asked: Option<RtcOverrides>, model: Option<RtcOverrides>, info: &PolicyInfo) -> ServeResult<Option<RtcSettings>> {
    if asked.is_some_and(|r| r.enabled != Some(false)) && info.family != RTC_FAMILY {
        return Err(ServeError::invalid("rtc", format!("a {} model has no flow-matching sampler to guide; use `crossfade`", info.family)));
    }
    let on = match (asked, model) {
        (Some(a), _) if a.enabled == Some(false) => false,
        (Some(_), _) => true,
        (None, Some(m)) => m.enabled != Some(false),
        (None, None) => false,
    };
    if !on {
        return Ok(None);
    }
    let (a, m) = (asked.unwrap_or_default(), model.unwrap_or_default());
    let max_guidance = a.max_guidance.or(m.max_guidance).unwrap_or(5.0);
    if !max_guidance.is_finite() || max_guidance < 0.0 {
        return Err(ServeError::invalid("rtc.max_guidance", format!("must be finite and >= 0, got {max_guidance}")));
    }
    let execution_horizon = a.execution_horizon.or(m.execution_horizon);
    check_horizon(execution_horizon, info.horizon, "rtc.execution_horizon")?;
    Ok(Some(RtcSettings { schedule: a.schedule.or(m.schedule).unwrap_or(Schedule::Exp), max_guidance, execution_horizon }))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn info(family: &str) -> PolicyInfo {
        PolicyInfo {
            family: family.into(),
            cameras: vec!["primary".into()],
            min_images: None,
            image_size: 224,
            proprio_dim: None,
            action_dim: 2,
            horizon: 8,
            num_layers: 4,
            default_uaor: None,
            action_low: vec![-1.0; 2],
            action_high: vec![1.0; 2],
            sampling: None,
        }
    }

    fn field(r: ServeResult<JoinPlan>) -> Option<String> {
        r.err().and_then(|e| e.field)
    }

    #[test]
    fn nothing_asked_is_plain() -> ServeResult<()> {
        let p =
            plan(&TimelineInput { timestep: Some(7), ..Default::default() }, &info("openvla-oft"), &JoinDefaults::default(), vec![vec![0.0; 2]], Some(1.0))?;
        assert_eq!((p.start_timestep, p.delay, p.method), (7, 0, Method::Plain));
        Ok(())
    }

    #[test]
    fn delay_is_stated_or_estimated_from_latency_and_rate() -> ServeResult<()> {
        let oft = info("openvla-oft");
        let stated = TimelineInput { delay_steps: Some(3), ..Default::default() };
        let p = plan(&stated, &oft, &JoinDefaults::default(), vec![], None)?;
        assert_eq!((p.delay, p.delay_estimated), (3, false));
        assert_eq!(p.method, Method::Crossfade { schedule: Schedule::Linear, execution_horizon: None });
        let defaults = JoinDefaults { chunking: ChunkingConfig { control_hz: Some(20.0), ..Default::default() }, rtc: None };
        // 120 ms at 20 Hz = 2.4 steps: the third step is already due.
        let p = plan(&TimelineInput::default(), &oft, &defaults, vec![], Some(0.12))?;
        assert_eq!((p.delay, p.delay_estimated), (3, true));
        let p = plan(&TimelineInput { control_hz: Some(1000.0), ..Default::default() }, &oft, &defaults, vec![], Some(1.0))?;
        assert_eq!(p.delay, 7, "cut to the horizon");
        Ok(())
    }

    #[test]
    fn bad_knobs_name_their_field() {
        let oft = info("openvla-oft");
        let d = JoinDefaults::default();
        let with = |t: TimelineInput| field(plan(&t, &oft, &d, vec![], None));
        assert_eq!(with(TimelineInput { delay_steps: Some(8), ..Default::default() }), Some("delay_steps".into()));
        assert_eq!(with(TimelineInput { control_hz: Some(0.0), ..Default::default() }), Some("control_hz".into()));
        assert_eq!(with(TimelineInput { prev_actions: Some(vec![vec![0.0; 3]]), ..Default::default() }), Some("prev_actions[0]".into()));
        assert_eq!(with(TimelineInput { prev_actions: Some(vec![vec![0.0; 2]; 9]), ..Default::default() }), Some("prev_actions".into()));
        assert_eq!(with(TimelineInput { prev_actions: Some(vec![vec![0.0, f64::NAN]]), ..Default::default() }), Some("prev_actions[0][1]".into()));
        let s = Some(CrossfadeOverrides { execution_horizon: Some(9), ..Default::default() });
        assert_eq!(with(TimelineInput { crossfade: s, ..Default::default() }), Some("crossfade.execution_horizon".into()));
        assert_eq!(with(TimelineInput { rtc: Some(RtcOverrides::default()), ..Default::default() }), Some("rtc".into()));
        let pi0 = info("pi0");
        let bad = TimelineInput { rtc: Some(RtcOverrides { max_guidance: Some(-1.0), ..Default::default() }), ..Default::default() };
        assert_eq!(field(plan(&bad, &pi0, &d, vec![], None)), Some("rtc.max_guidance".into()));
    }

    #[test]
    fn rtc_defaults_follow_the_issue_and_can_be_turned_off() -> ServeResult<()> {
        let pi0 = info("pi0");
        let configured = JoinDefaults { rtc: Some(RtcOverrides::default()), ..Default::default() };
        let p = plan(&TimelineInput::default(), &pi0, &configured, vec![], None)?;
        assert_eq!(p.method, Method::Rtc(RtcSettings { schedule: Schedule::Exp, max_guidance: 5.0, execution_horizon: None }));
        let off = TimelineInput { rtc: Some(RtcOverrides { enabled: Some(false), ..Default::default() }), ..Default::default() };
        assert!(matches!(plan(&off, &pi0, &configured, vec![], None)?.method, Method::Crossfade { .. }));
        Ok(())
    }
}
