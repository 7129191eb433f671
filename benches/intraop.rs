//! The whole intra-operative registration (`intraop::register`: joint device per view →
//! multi-view device → rigid spine → vertebra by vertebra) with the `fast` and `standard`
//! settings, on reduced problems built here:
//!
//! * `intraop_ct/ci_{1,3}view_2vert_{fast,standard}`: the example CT (when
//!   `scripts/fetch-ct.sh` has put it in `.cache/diffdrr/example-ct` or `FORAMEN_CT_DIR` names
//!   it; skipped with a notice otherwise), trial 0 of the CI preset (2 device configurations,
//!   384² images) with two vertebrae (L1, L2) instead of five, in its reference view alone or in
//!   all 3 views (each sample of that one is a minute or more: select with a filter, e.g.
//!   `cargo bench --bench intraop -- 1view`);
//! * `intraop_phantom_fast`: synthetic phantoms (a 16 mm device and two 16 mm "vertebrae",
//!   3 views, 2 configurations, 384²), always.
//!
//! `cargo bench --bench intraop` (docs/registration.md, "Speed", has the measured numbers).

use std::hint::black_box;
use std::time::Duration;

use criterion::{Criterion, criterion_group, criterion_main};
use foramen_geometry::nalgebra::{UnitQuaternion, Vector3};
use foramen_geometry::{Carm, CarmView, Ct, Device, Frame, Point, Pose, Voxel};
use foramen_imaging::camera::CarmGeometry;
use foramen_imaging::device::{DeviceDesign, RasterSettings};
use foramen_imaging::drr::{DrrObject, DrrSettings, PreparedVolume, render};
use foramen_imaging::image::Image;
use foramen_imaging::volume::Volume;
use foramen_registration::intraop::{
    ImageKind, IntraopDevice, IntraopImage, IntraopInit, IntraopProblem, IntraopSettings, IntraopSpine,
    REFERENCE_PIXEL_MM, SpineInit, SpineObject, nominal_ap, register,
};
use foramen_registration::workflows::VertebraObject;
use foramen_study::anatomy::{Anatomy, default_ct_dir};
use foramen_study::trial::{StudyConfig, sample, simulate};

/// Images of `views` views, device images per configuration then the spine image, as the problem
/// lists them.
fn images<'a>(spine: &'a [Image], device: &'a [Vec<Image>], g: CarmGeometry) -> Vec<IntraopImage<'a>> {
    let mut out = Vec::new();
    for (k, s) in spine.iter().enumerate() {
        out.push(IntraopImage {
            image: s,
            geometry: g,
            kind: ImageKind::Spine,
            view: k,
            config: 0,
        });
    }
    for (k, v) in device.iter().enumerate() {
        for (j, d) in v.iter().enumerate() {
            out.push(IntraopImage {
                image: d,
                geometry: g,
                kind: ImageKind::Device,
                view: k,
                config: j,
            });
        }
    }
    out
}

fn example_ct(c: &mut Criterion) {
    let dir = default_ct_dir();
    if !dir.join("cxr.nii.gz").exists() {
        eprintln!(
            "intraop bench: no example CT in {} (scripts/fetch-ct.sh); skipping the CT benches",
            dir.display()
        );
        return;
    }
    let anatomy = Anatomy::load(&dir, &["vertebrae_L1", "vertebrae_L2"]).expect("example CT");
    let config = StudyConfig::ci();
    let model = DeviceDesign::default()
        .build(&RasterSettings::default())
        .expect("device model");
    let prepared = PreparedVolume::new(&model.volume);
    let setup = sample(&anatomy, &config, 20221101, 0);
    let sim = simulate(&anatomy, &prepared, &setup, &config);
    let g = foramen_study::trial::detector(&config);
    let problem = |views: usize| IntraopProblem {
        images: images(&sim.spine[..views], &sim.device[..views], g),
        device: Some(IntraopDevice {
            volume: &prepared,
            rotation_centre: model.rotation_centre,
        }),
        configs: setup.configs.clone(),
        spine: Some(IntraopSpine {
            vertebrae: anatomy
                .vertebrae
                .iter()
                .zip(anatomy.objects())
                .map(|(v, object)| SpineObject {
                    name: v.name.clone(),
                    object,
                })
                .collect(),
            context: Some(&anatomy.prepared_background),
        }),
        init: IntraopInit {
            device: setup.device_init[..views].to_vec(),
            spine: Some(SpineInit::Manual(setup.spine_init)),
            reported_views: Vec::new(),
        },
        seed: 20221101,
    };
    let mut group = c.benchmark_group("intraop_ct");
    group.sample_size(10).warm_up_time(Duration::from_millis(1));
    // One view (joint device, rigid spine, two vertebrae), then the whole 3-view pipeline.
    for (name, views, settings) in [
        ("ci_1view_2vert_fast", 1, IntraopSettings::fast()),
        ("ci_1view_2vert_standard", 1, IntraopSettings::standard()),
        ("ci_3view_2vert_fast", 3, IntraopSettings::fast()),
    ] {
        let p = problem(views);
        group.bench_function(name, |b| {
            b.iter(|| black_box(register(black_box(&p), &settings, &mut |_| {}).expect("registration")));
        });
    }
    group.finish();
}

/// A small asymmetric phantom, 1 mm voxels, centred `z` mm along its frame's z axis.
fn phantom<F: Frame>(z: f64) -> Volume<F> {
    let n = 16;
    let data = (0..n * n * n)
        .map(|p| {
            let (i, j, k) = (p % n, (p / n) % n, p / (n * n));
            let rod = (i as f64 - 5.0).powi(2) + (j as f64 - 9.0).powi(2) < 5.0;
            let ball = (i as f64 - 11.0).powi(2) + (j as f64 - 5.0).powi(2) + (k as f64 - 8.0).powi(2) < 7.0;
            0.01 + if rod { 0.05 } else { 0.0 } + if ball { 0.08 } else { 0.0 }
        })
        .collect();
    let c = -(n as f64 - 1.0) / 2.0;
    Volume::new(
        [n; 3],
        [1.0; 3],
        Pose::<F, Voxel>::from_parts(Vector3::new(c, c, c + z), UnitQuaternion::identity()),
        data,
    )
    .expect("phantom")
}

fn phantoms(c: &mut Criterion) {
    // 1536 CIOS pixels binned 4×: the 0.25 level's scale.
    let g = CarmGeometry::centred(384, 384, REFERENCE_PIXEL_MM * 4.0, 1020.0);
    let device = phantom::<Device>(0.0);
    // Two "vertebrae" 20 mm apart along CT z.
    let vertebrae = [phantom::<Ct>(10.0), phantom::<Ct>(-10.0)];
    let pd = PreparedVolume::new(&device);
    let pv: Vec<PreparedVolume<Ct>> = vertebrae.iter().map(PreparedVolume::new).collect();
    let iso = Vector3::new(0.0, 0.0, 700.0);
    let views: Vec<Pose<CarmView, Carm>> = [0.0f64, 0.38, -0.4]
        .iter()
        .map(|a| {
            let r = UnitQuaternion::from_axis_angle(&Vector3::y_axis(), *a);
            Pose::<Carm, CarmView>::from_parts(iso - r * iso, r).inverse()
        })
        .collect();
    let dev_truth: Pose<Carm, Device> = Pose::from_parts(
        Vector3::new(-3.0, 4.0, 640.0),
        UnitQuaternion::from_euler_angles(0.4, 0.2, -0.3),
    );
    let configs: Vec<Pose<Device, Device>> = vec![
        Pose::identity(),
        Pose::from_parts(
            Vector3::new(6.0, -3.0, 2.0),
            UnitQuaternion::from_euler_angles(0.1, 0.1, -0.1),
        ),
    ];
    let spine = nominal_ap(&Point::<Ct>::origin(), 700.0);
    let spine_objects: Vec<DrrObject<'_>> = vertebrae.iter().map(|v| DrrObject::new(v, spine)).collect();
    let spine_images: Vec<Image> = views
        .iter()
        .map(|v| {
            let objs: Vec<DrrObject<'_>> = spine_objects.iter().map(|o| o.in_view(v)).collect();
            render(&g, &objs, &DrrSettings::default())
        })
        .collect();
    let device_images: Vec<Vec<Image>> = views
        .iter()
        .map(|v| {
            configs
                .iter()
                .map(|cfg| {
                    let mut objs: Vec<DrrObject<'_>> = spine_objects.iter().map(|o| o.in_view(v)).collect();
                    objs.push(DrrObject::new(&device, dev_truth * *cfg).in_view(v));
                    render(&g, &objs, &DrrSettings::default())
                })
                .collect()
        })
        .collect();
    let nudge = Pose::<Carm, Carm>::from_parts(
        Vector3::new(2.0, -1.5, 3.0),
        UnitQuaternion::from_euler_angles(0.03, -0.02, 0.04),
    );
    let device_init = views
        .iter()
        .map(|v| {
            let t: Pose<CarmView, Device> = *v * dev_truth;
            nudge * Pose::<Carm, Device>::from_isometry(*t.isometry())
        })
        .collect();
    let objects: Vec<VertebraObject<'_>> = pv
        .iter()
        .zip([10.0, -10.0])
        .map(|(volume, z)| VertebraObject {
            volume,
            centroid: Point::from(foramen_geometry::nalgebra::Point3::new(0.0, 0.0, z)),
        })
        .collect();
    let problem = IntraopProblem {
        images: images(&spine_images, &device_images, g),
        device: Some(IntraopDevice {
            volume: &pd,
            rotation_centre: Point::origin(),
        }),
        configs,
        spine: Some(IntraopSpine {
            vertebrae: objects
                .iter()
                .enumerate()
                .map(|(i, o)| SpineObject {
                    name: format!("phantom{i}"),
                    object: *o,
                })
                .collect(),
            context: None,
        }),
        init: IntraopInit {
            device: device_init,
            spine: Some(SpineInit::Manual(nudge * spine)),
            reported_views: Vec::new(),
        },
        seed: 7,
    };
    let settings = IntraopSettings::fast();
    let mut group = c.benchmark_group("intraop_phantom");
    group.sample_size(10).warm_up_time(Duration::from_millis(1));
    group.bench_function("fast", |b| {
        b.iter(|| black_box(register(black_box(&problem), &settings, &mut |_| {}).expect("registration")));
    });
    group.finish();
}

criterion_group!(benches, phantoms, example_ct);
criterion_main!(benches);
