//! A simulated procedure whose controller runs with the simulated calibration (issue 5) instead
//! of the true chain: core/calibration's simulated calibration against the world's true chain,
//! seeded from the scenario seed. It completes, its log replays bit for bit, the logged
//! configuration holds the calibration, and the tip error stays within a bound.

mod common;

use foramen_calibration::CalibrationBounds;
use foramen_calibration::simulate::BbSource;
use foramen_controller::PhaseKind;
use foramen_logs::reader::ProcedureLog;
use foramen_logs::replay;
use foramen_sim::ScenarioConfig;
use foramen_sim::calibration::simulated_calibration;

/// The bound on the true tip error with the simulated calibration. Measured over seeds 1–20
/// (`foramen simulate --calibration simulate --runs 20 --no-log`): 0.496 mm mean, 1.143 mm
/// max (the true chain: 0.065 / 0.160 mm); the calibrated tip is off the true one by 0.46–1.45
/// mm in the flange, and the tracker closes the loop on the calibrated tip.
const TIP_ERROR_BOUND_MM: f64 = 1.5;

#[test]
fn a_procedure_with_the_simulated_calibration_completes_and_replays_bit_exactly() {
    for seed in [1, 2] {
        let mut cfg = ScenarioConfig {
            seed,
            ..ScenarioConfig::default()
        };
        let cal = simulated_calibration(&cfg, BbSource::Gaussian, &CalibrationBounds::default()).unwrap();
        let report = cal.report.as_ref().unwrap();
        assert_eq!(
            report.settings.seed, seed,
            "the calibration is seeded from the scenario"
        );
        assert_ne!(
            cal.controller,
            foramen_sim::true_chain().calibration(),
            "the controller gets the estimate, not the truth"
        );
        cfg.calibration = Some(cal.controller.clone());
        let (bytes, outcome) = common::simulate_with(cfg);
        assert_eq!(
            outcome.final_phase,
            PhaseKind::Done,
            "seed {seed}: {:?}",
            outcome.transitions
        );
        assert_eq!(outcome.targets.len(), 2, "seed {seed}");
        for t in &outcome.targets {
            assert!(
                t.tip_error_mm <= TIP_ERROR_BOUND_MM && t.in_zone,
                "seed {seed} target {}: tip error {} mm",
                t.target,
                t.tip_error_mm
            );
        }
        let log = ProcedureLog::from_bytes(&bytes).unwrap();
        assert_eq!(log.config.calibration, cal.controller, "the log holds the calibration");
        let r = replay(&log);
        assert!(r.divergence.is_none(), "seed {seed}: {:?}", r.divergence);
        assert_eq!(r.inputs, outcome.inputs);
    }
}
