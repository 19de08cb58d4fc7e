//! Settings fields drawn from the library's description of them (`pipeline::settings`): a field
//! offers exactly the range its stage accepts, and a stage the panels know nothing of gets its
//! fields from its slot ([`crate::app::stage::Stage::settings`]) like the built-in ones.

use crate::app::document::Command;
use crate::pipeline::settings::{Describe, SettingInfo};

/// One field: its label (with the setting's hint) and a drag value in the setting's range; the
/// new value when the user changed it.
pub(crate) fn setting_field(ui: &mut egui::Ui, info: &SettingInfo, value: f64) -> Option<f64> {
    let mut edited = value;
    let label = ui.label(info.name).on_hover_text(info.hint);
    let drag = egui::DragValue::new(&mut edited).range(info.min..=info.max);
    let drag = if info.integer {
        // About a hundredth of the value per point dragged, one at least.
        drag.fixed_decimals(0).speed((value.abs() / 200.0).max(1.0))
    } else if value != 0.0 {
        drag.speed(value.abs() * 0.1)
    } else {
        drag.speed((info.max - info.min) * 1e-3)
    };
    let response = ui.add(drag).labelled_by(label.id).on_hover_text(info.hint);
    (response.changed() && edited != value).then_some(edited)
}

/// Described settings in a two-column grid, the advanced ones under a collapsed "more
/// settings"; the (name, value) of each field the user changed.
pub(crate) fn settings_grid(ui: &mut egui::Ui, salt: &str, values: &[(SettingInfo, f64)]) -> Vec<(&'static str, f64)> {
    let mut changed = Vec::new();
    let mut grid = |ui: &mut egui::Ui, advanced: bool| {
        egui::Grid::new((salt, advanced)).num_columns(2).show(ui, |ui| {
            for (info, value) in values.iter().filter(|(i, _)| i.advanced == advanced) {
                if let Some(v) = setting_field(ui, info, *value) {
                    changed.push((info.name, v));
                }
                ui.end_row();
            }
        });
    };
    grid(ui, false);
    if values.iter().any(|(i, _)| i.advanced) {
        egui::CollapsingHeader::new("more settings").id_salt((salt, "more")).show(ui, |ui| grid(ui, true));
    }
    changed
}

/// The main (not advanced) described settings as fields in a row (a tab's toolbar).
pub(crate) fn settings_row(ui: &mut egui::Ui, values: &[(SettingInfo, f64)]) -> Vec<(&'static str, f64)> {
    values
        .iter()
        .filter(|(i, _)| !i.advanced)
        .filter_map(|(info, value)| setting_field(ui, info, *value).map(|v| (info.name, v)))
        .collect()
}

/// A stage's settings from its slot, as a grid; each change becomes a command to the stage.
pub(crate) fn stage_settings_grid(
    ui: &mut egui::Ui,
    stage: &'static str,
    values: &[(SettingInfo, f64)],
    out: &mut Vec<Command>,
) {
    for (name, value) in settings_grid(ui, stage, values) {
        out.push(Command::SetStageSetting { stage, name, value });
    }
}

/// The main described settings of a settings struct as fields in a row, edited in place.
pub(crate) fn edit_settings_row<S: Describe>(ui: &mut egui::Ui, settings: &mut S) {
    for (name, value) in settings_row(ui, &crate::pipeline::settings::values(settings)) {
        crate::pipeline::settings::set(settings, name, value);
    }
}
