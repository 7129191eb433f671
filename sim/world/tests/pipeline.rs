//! The real registration pipeline inside the simulated OR (issue 7).

use std::path::PathBuf;
use std::sync::Arc;

use foramen_controller::PhaseKind;
use foramen_sim::pipeline::{PipelineSettings, load_assets};
use foramen_sim::{OrSettings, Scenario, ScenarioConfig};

fn ct_dir() -> PathBuf {
    // Tests run in the crate's folder; the example CT is cached at the workspace root.
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../..");
    match std::env::var_os("FORAMEN_CT_DIR") {
        Some(d) => PathBuf::from(d),
        None => root.join(".cache/diffdrr/example-ct"),
    }
}

fn plan_path() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../plans/example-ct.plan.json")
}

/// The whole default procedure (6 targets) with the fast settings; prints the report.
#[test]
#[ignore = "loads the example CT and runs the whole registration (188 s of CPU in release)"]
fn pipeline_procedure_on_the_example_ct() {
    let t = std::time::Instant::now();
    let (plan, assets) = load_assets(&ct_dir(), &plan_path()).expect("example CT and plan");
    eprintln!("assets loaded in {:.1} s", t.elapsed().as_secs_f64());
    let settings = match std::env::var("FORAMEN_PIPELINE_SETTINGS").as_deref() {
        Ok("tiny") => OrSettings {
            registration: PipelineSettings::tiny(1),
            ..OrSettings::new(1)
        },
        _ => OrSettings::new(1),
    };
    let mut settings = settings;
    let mut cfg = ScenarioConfig::default();
    if std::env::var_os("FORAMEN_PIPELINE_EXACT").is_some() {
        settings.carm.setup_mm = 0.0;
        settings.carm.setup_deg = 0.0;
        settings.carm.repeat_mm = 0.0;
        settings.carm.repeat_deg = 0.0;
        settings.placement_mm = 0.0;
        settings.placement_deg = 0.0;
        cfg.dh_error_mm = 0.0;
        cfg.dh_error_rad = 0.0;
    }
    let mut s = Scenario::with_pipeline(cfg, plan, Arc::new(assets), settings).expect("set-up");
    let o = s.run();
    eprintln!(
        "run in {:.1} s (registration {:.1} s)",
        t.elapsed().as_secs_f64(),
        s.operating_room().unwrap().wall_s
    );
    if let Some(dir) = std::env::var_os("FORAMEN_PIPELINE_DUMP") {
        let obs = &s.operating_room().unwrap().observations;
        let mut all: Vec<(String, &foramen_imaging::image::Image)> = Vec::new();
        for (k, sp) in obs.spine.iter().enumerate() {
            if let Some(i) = sp {
                all.push((format!("spine{k}"), i));
            }
            for (j, d) in obs.device[k].iter().enumerate() {
                if let Some(i) = d {
                    all.push((format!("dev{k}{j}"), i));
                }
            }
        }
        for (name, img) in all {
            let lo = img.pixels.iter().copied().fold(f32::INFINITY, f32::min);
            let hi = img.pixels.iter().copied().fold(0.0f32, f32::max);
            let mut bytes = format!("P5 {} {} 255\n", img.width, img.height).into_bytes();
            bytes.extend(
                img.pixels
                    .iter()
                    .map(|v| (((v - lo) / (hi - lo).max(1e-6)).sqrt() * 255.0) as u8),
            );
            std::fs::write(PathBuf::from(&dir).join(format!("{name}.pgm")), bytes).unwrap();
        }
    }
    let r = o.registration.as_ref().expect("a registration ran");
    for f in &s.operating_room().unwrap().finals {
        eprintln!("{f:?}");
    }
    eprintln!("{:#?}", r.vertebrae);
    eprintln!("{:#?}", r.device);
    eprintln!("{:#?}", r.views);
    eprintln!("{:#?}", r.init);
    eprintln!("{:?}", s.operating_room().unwrap().stage_seconds);
    eprintln!("{:?}", r.result.as_ref().map(|r| &r.metrics));
    eprintln!("{:?}", r.error);
    eprintln!("{:?}", o.final_phase);
    eprintln!("{:#?}", o.targets);
    eprintln!(
        "{:?}",
        o.guard_events
            .iter()
            .filter(|g| g.2 != foramen_controller::output::Decision::Limit)
            .collect::<Vec<_>>()
    );
    assert_eq!(o.final_phase, PhaseKind::Done, "{:?}", o.guard_events);
    assert_eq!(o.targets.len(), 6);
    assert!(r.error.is_none());
    for e in r.vertebrae.iter().chain(&r.device).chain(&r.views) {
        assert!(e.mm < 2.0 && e.deg < 1.5, "{e:?}");
    }
    for t in &o.targets {
        assert!(t.in_zone && t.tip_error_mm < 2.0, "{t:?}");
    }
}

mod no_leak {
    use std::path::PathBuf;
    use std::sync::Arc;

    use foramen_geometry::nalgebra::{UnitQuaternion, Vector3};
    use foramen_geometry::{Ct, DeviceMarker, PatientRef, Pose, RawPose, Vertebra, Voxel};
    use foramen_imaging::device::{DeviceDesign, RasterSettings};
    use foramen_imaging::drr::PreparedVolume;
    use foramen_imaging::image::Image;
    use foramen_imaging::labels::ObjectVolume;
    use foramen_imaging::volume::Volume;
    use foramen_sim::pipeline::PipelineAssets;
    use foramen_sim::{Observations, OrSettings, Scenario, ScenarioConfig};
    use foramen_study::anatomy::Anatomy;

    /// A stand-in anatomy (two small blocks where the default scenario's plan has its first
    /// target): the input's construction needs no real CT.
    fn tiny_assets(at: [f64; 3]) -> PipelineAssets {
        let block = |dz: f64| {
            let c = Vector3::new(at[0] - 3.0, at[1] - 3.0, at[2] - 3.0 + dz);
            Volume::<Ct>::new(
                [4, 4, 4],
                [2.0; 3],
                Pose::<Ct, Voxel>::from_parts(c, UnitQuaternion::identity()),
                vec![0.02; 64],
            )
            .unwrap()
        };
        let vertebrae: Vec<ObjectVolume> = [0.0, -30.0]
            .iter()
            .enumerate()
            .map(|(i, dz)| ObjectVolume {
                name: format!("v{i}"),
                label: i as u16 + 1,
                volume: block(*dz),
                crop_origin: [0; 3],
                centroid_frame: Pose::<Ct, Vertebra>::from_parts(
                    Vector3::new(at[0], at[1], at[2] + dz),
                    UnitQuaternion::identity(),
                ),
                principal_sd_mm: [2.0; 3],
                voxel_count: 64,
            })
            .collect();
        let background = block(60.0);
        let anatomy = Anatomy {
            dir: PathBuf::from("none"),
            prepared_background: PreparedVolume::new(&background),
            prepared: vertebrae.iter().map(|v| PreparedVolume::new(&v.volume)).collect(),
            background,
            vertebrae,
        };
        let device = DeviceDesign::default()
            .build(&RasterSettings {
                voxel_mm: 0.75,
                supersample: 1,
            })
            .unwrap();
        PipelineAssets::new(anatomy, device)
    }

    fn scenario_with(seed: u64, or: OrSettings) -> Result<Scenario, foramen_sim::pipeline::PipelineError> {
        let base = Scenario::new(ScenarioConfig::default());
        let plan = base.plan().clone();
        let t = plan.targets[0].line.target.to_array();
        Scenario::with_pipeline(
            ScenarioConfig {
                seed,
                ..ScenarioConfig::default()
            },
            plan,
            Arc::new(tiny_assets(t)),
            or,
        )
    }

    fn scenario(seed: u64) -> Scenario {
        scenario_with(seed, OrSettings::new(seed)).unwrap()
    }

    #[test]
    fn a_device_taught_into_the_patient_is_refused_naming_its_height() {
        for h in [0.0, 20.0] {
            let Err(e) = scenario_with(
                1,
                OrSettings {
                    device_height_mm: h,
                    ..OrSettings::new(1)
                },
            ) else {
                panic!("device {h} mm above the spine centre was accepted");
            };
            let e = e.to_string();
            assert!(e.contains(&format!("device_height_mm = {h}")), "{e}");
            assert!(e.contains("highest skin entry"), "{e}");
        }
        // The default height leaves room.
        assert!(scenario_with(1, OrSettings::new(1)).is_ok());
    }

    fn observations(s: &Scenario, value: f32) -> Observations {
        let g = s.operating_room().unwrap().settings().carm.detector();
        let img = |v: f32| Image {
            width: g.width,
            height: g.height,
            pixels: vec![v; g.width * g.height],
        };
        let n = s.controller.config().acquisition.configs.len();
        let views = usize::from(s.controller.config().acquisition.views);
        Observations {
            spine: (0..views).map(|k| Some(img(value + k as f32))).collect(),
            device: (0..views)
                .map(|k| (0..n).map(|j| Some(img(value + 10.0 * k as f32 + j as f32))).collect())
                .collect(),
            joints: s
                .controller
                .config()
                .acquisition
                .configs
                .iter()
                .map(|q| Some(*q))
                .collect(),
        }
    }

    /// The registration's input is built from the observations, the nominal set-up, the
    /// controller's measurements and configuration and the plan only: two worlds whose truth
    /// differs (patient placement, spine deformation, C-arm set-up and repeatability, robot
    /// kinematics) but that observed the same give the same input, hence the same registration.
    #[test]
    fn the_registration_input_holds_no_ground_truth() {
        let mut a = scenario(1);
        let mut b = scenario(2);
        // The truths differ…
        assert_ne!(
            a.true_mean_line(0),
            b.true_mean_line(0),
            "the two worlds must differ in truth"
        );
        assert_ne!(a.true_tip_sf(), b.true_tip_sf());
        // …the observations are the same.
        let obs = observations(&a, 100.0);
        a.operating_room_mut().unwrap().observations = obs.clone();
        b.operating_room_mut().unwrap().observations = obs;
        let markers: Vec<RawPose<PatientRef, DeviceMarker>> = (0..3)
            .map(|j| {
                Pose::<PatientRef, DeviceMarker>::from_parts(
                    Vector3::new(10.0 * j as f64, -20.0, 300.0),
                    UnitQuaternion::from_euler_angles(0.1 * j as f64, 0.2, 0.3),
                )
                .to_raw()
            })
            .collect();
        let ia = a.pipeline_input(7, &markers).unwrap();
        let ib = b.pipeline_input(7, &markers).unwrap();
        assert_eq!(ia, ib, "the input depends on the world's truth");
        // The input does follow what was observed (the comparison has teeth).
        b.operating_room_mut().unwrap().observations = observations(&b, 101.0);
        assert_ne!(ia, b.pipeline_input(7, &markers).unwrap());
        let mut moved = markers.clone();
        moved[1] = Pose::<PatientRef, DeviceMarker>::from_parts(
            Vector3::new(10.5, -20.0, 300.0),
            UnitQuaternion::from_euler_angles(0.1, 0.2, 0.3),
        )
        .to_raw();
        assert_ne!(ia, a.pipeline_input(7, &moved).unwrap());
    }

    #[test]
    fn a_missing_image_is_named() {
        let mut a = scenario(1);
        let mut obs = observations(&a, 100.0);
        obs.device[2][1] = None;
        a.operating_room_mut().unwrap().observations = obs;
        let e = a.pipeline_input(7, &[]).unwrap_err().to_string();
        assert!(e.contains("configuration 1 in view 2"), "{e}");
    }
}
