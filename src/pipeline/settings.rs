//! The numeric settings of a stage described once: each one's name, what it does, the range the
//! library accepts, and how it is read and written. The stage's own validation checks these
//! ranges ([`check_ranges`]) and the app draws its settings fields from the same description, so
//! a field never offers a value the stage refuses, nor refuses one it accepts.

/// One setting as a user sets it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SettingInfo {
    /// As a panel labels it and an error names it.
    pub name: &'static str,
    /// What it does, for a tooltip.
    pub hint: &'static str,
    /// The range the stage accepts, ends included.
    pub min: f64,
    pub max: f64,
    /// A count (whole numbers) rather than a real number.
    pub integer: bool,
    /// Drawn only when the user asks for more than the main settings.
    pub advanced: bool,
}

impl SettingInfo {
    /// A whole-number setting in `min..=max`.
    pub const fn count(name: &'static str, hint: &'static str, min: f64, max: f64) -> Self {
        SettingInfo { name, hint, min, max, integer: true, advanced: false }
    }
    /// A real-number setting in `min..=max`.
    pub const fn real(name: &'static str, hint: &'static str, min: f64, max: f64) -> Self {
        SettingInfo { name, hint, min, max, integer: false, advanced: false }
    }
    /// The same setting, shown only among the advanced ones.
    pub const fn advanced(self) -> Self {
        SettingInfo { advanced: true, ..self }
    }
    /// `value` brought into the range (and rounded, for a count).
    pub fn clamp(&self, value: f64) -> f64 {
        let value = value.clamp(self.min, self.max);
        if self.integer { value.round() } else { value }
    }
    /// Whether `value` is one the stage accepts.
    pub fn accepts(&self, value: f64) -> bool {
        value.is_finite() && value >= self.min && value <= self.max && (!self.integer || value.fract() == 0.0)
    }
}

/// A setting of the settings struct `S`: its description and its accessors.
pub struct Setting<S> {
    pub info: SettingInfo,
    pub get: fn(&S) -> f64,
    pub set: fn(&mut S, f64),
}

/// A [`Setting`] of a struct's field: `setting!(info, field)` for an `f64` field,
/// `setting!(info, field as T)` for one of another numeric type `T`.
macro_rules! setting {
    ($info:expr, $field:ident) => {
        Setting { info: $info, get: |s| s.$field, set: |s, v| s.$field = v }
    };
    ($info:expr, $field:ident as $ty:ty) => {
        Setting { info: $info, get: |s| s.$field as f64, set: |s, v| s.$field = v as $ty }
    };
}
pub(crate) use setting;

/// A settings struct whose numeric settings are described.
pub trait Describe: Sized + 'static {
    /// The described settings, in the order a panel shows them.
    const SETTINGS: &'static [Setting<Self>];
}

/// Every described setting of `settings` with its value.
pub fn values<S: Describe>(settings: &S) -> Vec<(SettingInfo, f64)> {
    S::SETTINGS.iter().map(|s| (s.info, (s.get)(settings))).collect()
}

/// Set the described setting `name` of `settings` to `value` (clamped into its range, rounded
/// for a count); false when `S` describes no setting of that name.
pub fn set<S: Describe>(settings: &mut S, name: &str, value: f64) -> bool {
    let Some(s) = S::SETTINGS.iter().find(|s| s.info.name == name) else { return false };
    if !value.is_finite() {
        return true;
    }
    (s.set)(settings, s.info.clamp(value));
    true
}

/// Every described setting of `settings` within its range: the first that is not is named,
/// with the range the stage accepts.
pub fn check_ranges<S: Describe>(settings: &S) -> Result<(), String> {
    for s in S::SETTINGS {
        let v = (s.get)(settings);
        if !s.info.accepts(v) {
            return Err(format!("{} {v}: choose {} to {}", s.info.name, s.info.min, s.info.max));
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pipeline::flow::FlowSettings;
    use crate::pipeline::morph::diffusion::morpher::DiffusionSettings;
    use crate::pipeline::morph::lift::LiftSettings;
    use crate::pipeline::splats::train::SplatSettings;

    /// Every default lies in its described range, and each setting taken just past either end
    /// (or to a fraction, for a count) is refused, naming the setting; set() clamps it back.
    fn described_ranges_hold<S: Describe + Default>() {
        assert!(!S::SETTINGS.is_empty());
        let d = S::default();
        check_ranges(&d).unwrap_or_else(|e| panic!("a default is out of its range: {e}"));
        for s in S::SETTINGS {
            let step = if s.info.integer { 1.0 } else { (s.info.max - s.info.min).abs() * 1e-3 };
            for bad in [s.info.min - step, s.info.max + step] {
                let mut x = S::default();
                (s.set)(&mut x, bad);
                // A count below 0 cannot be stored: the accessor saturates it to 0, which may be in range.
                if (s.get)(&x) != bad {
                    continue;
                }
                let err = check_ranges(&x).expect_err(s.info.name);
                assert!(err.starts_with(s.info.name), "{err}");
                assert!(set(&mut x, s.info.name, bad));
                assert!(s.info.accepts((s.get)(&x)), "{} clamped to {}", s.info.name, (s.get)(&x));
            }
        }
    }

    #[test]
    fn the_flows_described_settings_hold_its_defaults_and_refuse_what_lies_outside() {
        described_ranges_hold::<FlowSettings>();
    }

    #[test]
    fn the_splat_fits_described_settings_hold_its_defaults_and_refuse_what_lies_outside() {
        described_ranges_hold::<SplatSettings>();
    }

    #[test]
    fn the_diffusion_morphers_described_settings_hold_its_defaults_and_refuse_what_lies_outside() {
        described_ranges_hold::<DiffusionSettings>();
    }

    #[test]
    fn the_lifts_described_settings_hold_its_defaults_and_refuse_what_lies_outside() {
        described_ranges_hold::<LiftSettings>();
    }

    #[test]
    fn the_stages_own_checks_refuse_what_the_description_refuses() {
        let splats = SplatSettings { nodes: 20_001, ..Default::default() };
        let err = splats.validate().expect_err("nodes past the range").to_string();
        assert!(err.contains("nodes 20001: choose 3 to 20000"), "{err}");
        assert!(SplatSettings { nodes: 20_000, ..Default::default() }.validate().is_ok());
        let source: Vec<glam::Vec3> = (0..8).map(|i| glam::Vec3::new(i as f32, (i * i) as f32, 1.0)).collect();
        let flow = FlowSettings { hidden: 4097, steps: 1, ..Default::default() };
        let trained =
            crate::pipeline::flow::train_flow(&source, &[], &source, &[], &flow, &mut |_, _| {}, &Default::default());
        let Err(err) = trained else { panic!("a width past the range was trained") };
        let err = err.to_string();
        assert!(err.contains("hidden width 4097: choose 1 to 4096"), "{err}");
    }

    #[test]
    fn names_are_unique_and_unknown_names_are_refused() {
        fn unique<S: Describe>() {
            let mut names: Vec<_> = S::SETTINGS.iter().map(|s| s.info.name).collect();
            names.sort_unstable();
            names.dedup();
            assert_eq!(names.len(), S::SETTINGS.len());
        }
        unique::<FlowSettings>();
        unique::<SplatSettings>();
        unique::<DiffusionSettings>();
        unique::<LiftSettings>();
        assert!(!set(&mut FlowSettings::default(), "no such setting", 1.0));
    }
}
