//! The per-forward controller (spec §3): after each decoder layer it takes that layer's
//! Action Entropy per sample and marks which layers receive an injection; it records the
//! trace. Every decision is per sample, so a request's answer does not depend on its
//! batch-mates.

use serde::{Deserialize, Serialize};

use crate::params::{Params, Site, Trigger};
use crate::rng::SplitMix64;
use crate::Result;

/// What one sample of a batch asks of UaOR in this forward.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct SampleRequest {
    /// `None` = UaOR off for this sample.
    pub params: Option<Params>,
    /// Record per-layer entropies even when the trigger does not need them.
    pub trace: bool,
}

/// One layer of a trace. A decision taken at one layer acts on a later one (the next layer for
/// the paper's `next_ffn`): `triggered` says this layer's decision fired, `injected` that the
/// memory was blended into this layer's own sub-layer.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct LayerTrace {
    pub layer: usize,
    pub entropy: Option<f32>,
    /// This layer's decision fired: its injection lands at `layer + location offset`.
    #[serde(default)]
    pub triggered: bool,
    pub injected: bool,
}

#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Trace {
    pub layers: Vec<LayerTrace>,
}

struct SampleState {
    params: Option<Params>,
    trace: bool,
    window: (usize, usize),
    /// `marked[t]`: layer `t` receives the injection.
    marked: Vec<bool>,
    /// `triggered[t]`: layer `t`'s decision fired.
    triggered: Vec<bool>,
    entropy: Vec<Option<f32>>,
    fired: bool,
}

impl SampleState {
    fn new(num_layers: usize, req: SampleRequest) -> Result<Self> {
        if let Some(p) = &req.params {
            p.validate_for(num_layers)?;
        }
        let window = req.params.as_ref().map_or((0, 0), |p| p.window_for(num_layers));
        let mut state = Self {
            params: req.params,
            trace: req.trace,
            window,
            marked: vec![false; num_layers],
            triggered: vec![false; num_layers],
            entropy: vec![None; num_layers],
            fired: false,
        };
        state.plan_fixed_triggers(num_layers);
        Ok(state)
    }

    /// Whether `layer` may take a decision (inside the window, with a target in the stack).
    fn decides(&self, layer: usize, num_layers: usize) -> bool {
        let Some(p) = &self.params else { return false };
        layer >= self.window.0 && layer <= self.window.1 && layer + 1 < num_layers && layer + p.location.offset() < num_layers
    }

    /// `all` and `random` do not depend on entropy: their marks are known before layer 0.
    fn plan_fixed_triggers(&mut self, num_layers: usize) {
        let Some(p) = self.params.clone() else { return };
        let mut rng = match p.trigger {
            Trigger::Random { seed, .. } => Some(SplitMix64::new(seed)),
            _ => None,
        };
        for layer in 0..num_layers {
            if !self.decides(layer, num_layers) || (p.latch && self.fired) {
                continue;
            }
            let fire = match (p.trigger, rng.as_mut()) {
                (Trigger::All, _) => true,
                (Trigger::Random { rate, .. }, Some(r)) => r.next_f64() < rate as f64,
                _ => false,
            };
            if fire {
                self.fire(layer, p.location.offset());
            }
        }
    }

    fn wants_entropy(&self, layer: usize, num_layers: usize) -> bool {
        self.trace || self.entropy_decides(layer, num_layers)
    }

    fn entropy_decides(&self, layer: usize, num_layers: usize) -> bool {
        match &self.params {
            Some(p) => p.trigger == Trigger::Entropy && self.decides(layer, num_layers) && !(p.latch && self.fired),
            None => false,
        }
    }

    /// Records `u` for `layer`; returns true when the decision recomputes `layer` itself.
    fn observe(&mut self, layer: usize, u: f32, num_layers: usize) -> bool {
        self.entropy[layer] = Some(u);
        let fires = self.entropy_decides(layer, num_layers) && self.params.as_ref().is_some_and(|p| u > p.gamma);
        if !fires {
            return false;
        }
        let offset = self.params.as_ref().map_or(1, |p| p.location.offset());
        self.fire(layer, offset);
        offset == 0
    }

    fn fire(&mut self, layer: usize, offset: usize) {
        self.triggered[layer] = true;
        self.marked[layer + offset] = true;
        self.fired = true;
    }

    fn trace(&self) -> Option<Trace> {
        self.trace.then(|| Trace {
            layers: (0..self.marked.len())
                .map(|l| LayerTrace { layer: l, entropy: self.entropy[l], triggered: self.triggered[l], injected: self.marked[l] })
                .collect(),
        })
    }
}

/// Per-forward UaOR state for a batch.
pub struct Controller {
    num_layers: usize,
    samples: Vec<SampleState>,
}

impl Controller {
    /// Validates each sample's parameters against a stack of `num_layers`.
    pub fn new(num_layers: usize, requests: Vec<SampleRequest>) -> Result<Self> {
        let samples = requests.into_iter().map(|r| SampleState::new(num_layers, r)).collect::<Result<Vec<_>>>()?;
        Ok(Self { num_layers, samples })
    }

    pub fn num_layers(&self) -> usize {
        self.num_layers
    }

    pub fn batch_size(&self) -> usize {
        self.samples.len()
    }

    /// True when no sample needs any entropy or injection: the decoder runs plain.
    pub fn is_idle(&self) -> bool {
        self.samples.iter().all(|s| !s.trace && s.params.as_ref().is_none_or(|p| p.trigger == Trigger::None))
    }

    /// Whether sample `b` needs the logit lens after `layer`.
    pub fn wants_entropy(&self, layer: usize, b: usize) -> bool {
        self.samples.get(b).is_some_and(|s| s.wants_entropy(layer, self.num_layers))
    }

    /// The top-K of sample `b`'s entropy (the spec's 256 when it only asked for a trace).
    pub fn top_k(&self, b: usize) -> usize {
        self.samples.get(b).and_then(|s| s.params.as_ref()).map_or(256, |p| p.top_k)
    }

    pub fn any_wants_entropy(&self, layer: usize) -> bool {
        (0..self.samples.len()).any(|b| self.wants_entropy(layer, b))
    }

    /// The parameters of the injection sample `b` receives at `layer`'s `site`, if any.
    pub fn injection(&self, layer: usize, site: Site, b: usize) -> Option<&Params> {
        let s = self.samples.get(b)?;
        let p = s.params.as_ref()?;
        (s.marked.get(layer) == Some(&true) && p.location.site() == site).then_some(p)
    }

    pub fn any_injection(&self, layer: usize, site: Site) -> bool {
        (0..self.samples.len()).any(|b| self.injection(layer, site, b).is_some())
    }

    /// Takes `layer`'s entropies (`None` where not measured) and decides. Returns, per
    /// sample, whether `layer` must be recomputed with its injection (`current_*` locations).
    pub fn observe(&mut self, layer: usize, entropies: &[Option<f32>]) -> Vec<bool> {
        let n = self.num_layers;
        self.samples.iter_mut().zip(entropies).map(|(s, u)| u.is_some_and(|u| s.observe(layer, u, n))).collect()
    }

    /// The per-sample traces (`None` for samples that did not ask for one).
    pub fn traces(&self) -> Vec<Option<Trace>> {
        self.samples.iter().map(SampleState::trace).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::params::Location;

    fn req(params: Params) -> SampleRequest {
        SampleRequest { params: Some(params), trace: true }
    }

    fn run(ctrl: &mut Controller, u: &[f32]) -> Vec<bool> {
        for (l, &v) in u.iter().enumerate() {
            let want = ctrl.wants_entropy(l, 0);
            ctrl.observe(l, &[want.then_some(v)]);
        }
        ctrl.traces()[0].as_ref().unwrap().layers.iter().map(|l| l.injected).collect()
    }

    #[test]
    fn strict_threshold_marks_the_next_layer() -> Result<()> {
        let p = Params { gamma: 0.5, ..Params::default() };
        let mut c = Controller::new(5, vec![req(p)])?;
        // u_0 = gamma exactly does not fire (strict >); u_1 > gamma marks layer 2;
        // u_3 is last-but-one → layer 4; u_4 has no next layer.
        let inj = run(&mut c, &[0.5, 0.51, 0.1, 0.9, 0.99]);
        assert_eq!(inj, vec![false, false, true, false, true]);
        let t = c.traces()[0].clone().unwrap();
        assert_eq!(t.layers[0].entropy, Some(0.5));
        Ok(())
    }

    /// `triggered` marks the deciding layer, `injected` the layer its injection lands in.
    #[test]
    fn triggered_marks_the_deciding_layer_and_injected_its_target() -> Result<()> {
        let triggered = |c: &Controller| -> Vec<bool> { c.traces()[0].as_ref().unwrap().layers.iter().map(|l| l.triggered).collect() };
        let p = Params { gamma: 0.5, ..Params::default() };
        let mut c = Controller::new(5, vec![req(p.clone())])?;
        // u_4 > gamma but layer 4 has no next layer: it does not decide, so nothing fires.
        assert_eq!(run(&mut c, &[0.5, 0.51, 0.1, 0.9, 0.99]), vec![false, false, true, false, true]);
        assert_eq!(triggered(&c), vec![false, true, false, true, false]);
        let here = Params { location: Location::CurrentFfn, ..p };
        let mut c = Controller::new(4, vec![req(here)])?;
        assert_eq!(run(&mut c, &[0.9, 0.1, 0.7, 0.2]), vec![true, false, true, false]);
        assert_eq!(triggered(&c), vec![true, false, true, false]);
        let all = Params { trigger: Trigger::All, window: Some([1, 2]), ..Params::default() };
        let mut c = Controller::new(5, vec![req(all)])?;
        run(&mut c, &[0.0; 5]);
        assert_eq!(triggered(&c), vec![false, true, true, false, false]);
        Ok(())
    }

    #[test]
    fn gamma_one_never_fires() -> Result<()> {
        let p = Params { gamma: 1.0, ..Params::default() };
        let mut c = Controller::new(4, vec![req(p)])?;
        assert_eq!(run(&mut c, &[1.0, 1.0, 1.0, 1.0]), vec![false; 4]);
        Ok(())
    }

    #[test]
    fn window_latch_and_all() -> Result<()> {
        let w = Params { gamma: 0.1, window: Some([1, 2]), ..Params::default() };
        let mut c = Controller::new(6, vec![req(w)])?;
        assert_eq!(run(&mut c, &[0.9; 6]), vec![false, false, true, true, false, false]);
        let latch = Params { gamma: 0.1, latch: true, ..Params::default() };
        let mut c = Controller::new(6, vec![req(latch)])?;
        assert_eq!(run(&mut c, &[0.0, 0.9, 0.9, 0.9, 0.9, 0.9]), vec![false, false, true, false, false, false]);
        let all = Params { trigger: Trigger::All, ..Params::default() };
        let mut c = Controller::new(4, vec![req(all)])?;
        assert_eq!(run(&mut c, &[0.0; 4]), vec![false, true, true, true]);
        let none = Params { trigger: Trigger::None, gamma: 0.0, ..Params::default() };
        let mut c = Controller::new(4, vec![req(none)])?;
        assert_eq!(run(&mut c, &[0.9; 4]), vec![false; 4]);
        Ok(())
    }

    #[test]
    fn current_location_asks_for_a_recompute() -> Result<()> {
        let p = Params { gamma: 0.5, location: Location::CurrentFfn, ..Params::default() };
        let mut c = Controller::new(3, vec![req(p)])?;
        assert_eq!(c.observe(0, &[Some(0.2)]), vec![false]);
        assert_eq!(c.observe(1, &[Some(0.7)]), vec![true]);
        assert!(c.injection(1, Site::Ffn, 0).is_some());
        assert!(c.injection(1, Site::Attention, 0).is_none());
        Ok(())
    }

    #[test]
    fn decisions_are_per_sample() -> Result<()> {
        let lo = Params { gamma: 0.3, ..Params::default() };
        let hi = Params { gamma: 0.9, ..Params::default() };
        let mut c = Controller::new(3, vec![req(lo), req(hi), SampleRequest::default()])?;
        c.observe(0, &[Some(0.5), Some(0.5), None]);
        assert!(c.injection(1, Site::Ffn, 0).is_some());
        assert!(c.injection(1, Site::Ffn, 1).is_none());
        assert!(c.injection(1, Site::Ffn, 2).is_none());
        assert!(c.traces()[2].is_none());
        Ok(())
    }

    #[test]
    fn random_is_reproducible_and_hits_its_rate() -> Result<()> {
        let layers = 33;
        let plan = |seed: u64| -> Result<Vec<bool>> {
            let p = Params { trigger: Trigger::Random { rate: 0.3, seed }, ..Params::default() };
            let mut c = Controller::new(layers, vec![req(p)])?;
            Ok(run(&mut c, &vec![0.0; layers]))
        };
        assert_eq!(plan(7)?, plan(7)?);
        assert_ne!(plan(7)?, plan(8)?);
        let (mut hits, mut total) = (0usize, 0usize);
        for seed in 0..400 {
            let p = plan(seed)?;
            assert!(!p[0], "layer 0 is never injected");
            hits += p.iter().filter(|&&b| b).count();
            total += layers - 1;
        }
        let rate = hits as f64 / total as f64;
        assert!((rate - 0.3).abs() < 0.02, "rate {rate}");
        Ok(())
    }

    #[test]
    fn idle_and_validation() -> Result<()> {
        assert!(Controller::new(4, vec![SampleRequest::default()])?.is_idle());
        let none = Params { trigger: Trigger::None, ..Params::default() };
        assert!(Controller::new(4, vec![SampleRequest { params: Some(none), trace: false }])?.is_idle());
        assert!(!Controller::new(4, vec![req(Params::default())])?.is_idle());
        let bad = Params { window: Some([0, 4]), ..Params::default() };
        let err = Controller::new(4, vec![req(bad)]).err().unwrap();
        assert!(err.to_string().contains("`window`"), "{err}");
        Ok(())
    }
}
