//! Typed metrics rows: one struct per CSV, whose field names are the CSV header and
//! what the plots ask for by name (never a column number).

use super::train::TrainResult;
use std::path::Path;

/// Defines a row struct with `f64` fields, each with its CSV format: `COLUMNS` (the
/// header, in field order) and `csv()` (one formatted line).
macro_rules! metrics_row {
    ($(#[$m:meta])* $name:ident { $($(#[$fm:meta])* $field:ident : $fmt:literal),* $(,)? }) => {
        $(#[$m])*
        #[derive(Debug, Clone, Copy, PartialEq)]
        pub struct $name {
            $($(#[$fm])* pub $field: f64,)*
        }

        impl $name {
            /// The column names, in CSV order: the field names.
            pub const COLUMNS: &'static [&'static str] = &[$(stringify!($field)),*];

            /// The CSV header line (no newline).
            pub fn header() -> String {
                Self::COLUMNS.join(",")
            }

            /// The row as a CSV line (no newline).
            pub fn csv(&self) -> String {
                [$(format!($fmt, self.$field)),*].join(",")
            }
        }
    };
}

metrics_row! {
    /// A row of a training run's `metrics.csv`, every `--log-every` agent steps; the
    /// model figures are means over the model updates of the window (NaN: none).
    TrainRow {
        /// Agent steps.
        step: "{}",
        /// Q's Huber TD loss.
        q_loss: "{:.6}",
        /// GDM L1 over its self-fed rollout, [-1, 1] pixel units.
        gdm_l1: "{:.6}",
        /// GDM L2 likewise.
        gdm_l2: "{:.6}",
        /// The critic's Wasserstein estimate.
        gdm_w: "{:.6}",
        /// RP accuracy on its (oversampled) batches.
        rp_acc: "{:.4}",
        /// Q′'s Huber TD loss.
        qp_loss: "{:.6}",
        /// Mean planning time per decision, ms.
        planner_ms: "{:.3}",
        /// Agent steps per wall second.
        steps_per_s: "{:.1}",
        /// Exploration ε.
        epsilon: "{:.4}",
        /// Frames in the replay buffer.
        replay_frames: "{}",
    }
}

metrics_row! {
    /// A row of a model stage's `metrics.csv`, every `--row-every` model updates.
    ModelRow {
        /// Model updates.
        update: "{}",
        /// GDM L1 over its self-fed rollout.
        gdm_l1: "{:.6}",
        /// GDM L2.
        gdm_l2: "{:.6}",
        /// The critic's Wasserstein estimate.
        gdm_w: "{:.6}",
        /// RP accuracy.
        rp_acc: "{:.4}",
        /// Q′'s TD loss.
        qp_loss: "{:.6}",
        /// GDM L1 of the long self-fed chains' step (NaN without chains).
        chain_l1: "{:.6}",
        /// Share of self-fed GDM inputs.
        self_fed: "{:.4}",
        /// Model updates per wall second.
        updates_per_s: "{:.3}",
        /// `--gdm-best-of`: the chosen noise planes' loss over the first draw's (NaN at
        /// K = 1; after `updates_per_s`, so that rows of a stage begun before it line up).
        best_of: "{:.4}",
    }
}

metrics_row! {
    /// A row of `gats-train eval`'s `eval.csv`: rollout step k after a sync, each figure
    /// of [`super::eval::Fidelity`] at that k (`copy_*`: copying the synced frame).
    EvalRow {
        /// Rollout step after the sync, from 1.
        k: "{}",
        ball_px: "{:.3}",
        copy_ball_px: "{:.3}",
        ball_presence: "{:.4}",
        copy_ball_presence: "{:.4}",
        player_px: "{:.3}",
        copy_player_px: "{:.3}",
        opponent_px: "{:.3}",
        copy_opponent_px: "{:.3}",
        changed_l1: "{:.3}",
        copy_changed_l1: "{:.3}",
        psnr_db: "{:.3}",
        copy_psnr_db: "{:.3}",
        l1: "{:.4}",
        ball_lost: "{:.4}",
        ball_kept: "{:.4}",
        copy_ball_kept: "{:.4}",
        serve_early: "{:.4}",
        serve_late: "{:.4}",
        copy_serve_late: "{:.4}",
    }
}

/// A metrics CSV read back, columns by name.
pub struct Table {
    header: Vec<String>,
    rows: Vec<Vec<f64>>,
}

impl Table {
    /// Reads `path` (a header line, then numbers; an unreadable number is NaN).
    pub fn read(path: &Path) -> TrainResult<Table> {
        let text = std::fs::read_to_string(path)?;
        let mut lines = text.lines();
        let header = lines
            .next()
            .unwrap_or_default()
            .split(',')
            .map(str::to_string)
            .collect();
        let rows = lines
            .map(|l| {
                l.split(',')
                    .map(|x| x.parse().unwrap_or(f64::NAN))
                    .collect()
            })
            .collect();
        Ok(Table { header, rows })
    }

    /// `(first column, column `name`)` per row; empty when there is no such column.
    pub fn series(&self, name: &str) -> Vec<(f64, f64)> {
        let Some(i) = self.header.iter().position(|h| h == name) else {
            return Vec::new();
        };
        self.rows
            .iter()
            .filter_map(|r| Some((*r.first()?, *r.get(i)?)))
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rows_write_their_field_names_and_read_back_by_name() {
        let row = ModelRow {
            update: 40.0,
            gdm_l1: 0.5,
            gdm_l2: 0.25,
            gdm_w: f64::NAN,
            rp_acc: 0.75,
            qp_loss: 0.125,
            chain_l1: f64::NAN,
            self_fed: 1.0,
            updates_per_s: 0.2,
            best_of: 0.9375,
        };
        assert_eq!(
            ModelRow::header(),
            "update,gdm_l1,gdm_l2,gdm_w,rp_acc,qp_loss,chain_l1,self_fed,updates_per_s,best_of"
        );
        assert_eq!(
            row.csv(),
            "40,0.500000,0.250000,NaN,0.7500,0.125000,NaN,1.0000,0.200,0.9375"
        );
        let dir = std::env::temp_dir().join(format!("gats-metrics-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("m.csv");
        std::fs::write(&p, format!("{}\n{}\n", ModelRow::header(), row.csv())).unwrap();
        let t = Table::read(&p).unwrap();
        assert_eq!(t.series("rp_acc"), vec![(40.0, 0.75)]);
        assert!(t.series("gdm_w")[0].1.is_nan());
        assert!(t.series("no_such").is_empty());
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
