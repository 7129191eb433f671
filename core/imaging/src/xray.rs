//! The X-ray simulator: DRR line integrals → Poisson photon counts → intensity or `−log`
//! image, and the random spine deformation of the paper's simulation study (§III-B).
//!
//! # The image model
//!
//! For every pixel with line integral `L = ∫ μ dl` (the sum of the objects' DRRs, see
//! [`crate::drr`]):
//!
//! 1. expected counts `λ = N0 · exp(−L)`, with `N0` = [`XraySettings::photons_per_pixel`]
//!    (default 2000, the value of xreg's `create_synthetic_fluoro`; see
//!    `/work/shared/notes/xreg.md` §6);
//! 2. counts `c ~ Poisson(λ)` ([`XraySettings::noise`]; without noise `c = λ`);
//! 3. optionally a Gaussian detector blur of σ pixels on the counts (the scintillator's light
//!    spread acts on the detected quanta, so the noise is blurred too);
//! 4. the output ([`XrayOutput`]): the counts themselves, or the line integral estimate
//!    `−ln(max(c, 1) / N0)`. The floor of one photon guards `c = 0` (a pixel behind metal at low
//!    dose): such pixels read `ln N0` (7.6 for `N0 = 2000`) instead of infinity.
//!
//! Not modelled (as in xreg): scatter, the polychromatic spectrum and beam hardening, the heel
//! effect, electronic noise.
//!
//! # Determinism
//!
//! Row `v` of an image draws its Poisson deviates, left to right, from its own
//! [`StdRng`] seeded with `splitmix64(seed + (v + 1) · φ)` (φ = 0x9E37_79B9_7F4A_7C15), so
//! rows can be sampled in parallel and the image is bit-identical for any thread count. The
//! Poisson sampler is written here (Knuth's multiplication method below λ = 10, Hörmann's
//! PTRS transformed rejection above, as numpy does) with every transcendental function from
//! `libm`: `rand_distr`'s `Poisson` routes its float maths through `num-traits`, which uses
//! the platform's `std` maths in this workspace, so its bits could differ between platforms
//! (the reason `core/registration`'s CMA-ES draws its normals itself). `StdRng` is rand 0.9's
//! (ChaCha12); another rand version may change the stream.
//!
//! # Spine deformation
//!
//! [`random_spine_deformation`] draws, for each vertebra with centroid frame `T^CT_V`
//! ([`crate::labels::ObjectVolume::centroid_frame`]), a local rigid motion `M` (a
//! [`Pose<Vertebra, Vertebra>`]) of three rotations uniform in `±max` about the vertebra's own
//! x, y, z axes through its centroid (and optionally translations), and returns it with the
//! motion in CT coordinates `D = T^CT_V · M · (T^CT_V)⁻¹` ([`VertebraMotion::moved_from_original`],
//! a [`Pose<Ct, Ct>`] that maps a point of the pre-operative CT to where the deformed spine
//! puts it). A vertebra's crop is then rendered with `carm_from_ct · D`, and its ground-truth
//! pose is `T^Carm_V = carm_from_ct · T^CT_V · M` ([`VertebraMotion::carm_from_vertebra`]).
//! The simulated image is the sum of the soft-tissue background ([`soft_tissue_background`]:
//! the CT with those vertebrae's label voxels zeroed), each moved vertebra crop (masked to its
//! label) and the device.

use foramen_geometry::{Carm, Ct, Pose, Vertebra};
use nalgebra::{UnitQuaternion, Vector3};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use rayon::prelude::{
    IndexedParallelIterator, IntoParallelRefIterator, ParallelIterator, ParallelSlice, ParallelSliceMut,
};

use crate::camera::CarmGeometry;
use crate::drr::{DrrObject, DrrSettings, render};
use crate::image::Image;
use crate::labels::{LabelError, LabelVolume, ObjectVolume};
use crate::volume::Volume;

/// What the simulated pixels hold.
#[derive(Copy, Clone, Debug, PartialEq, Eq, Default)]
pub enum XrayOutput {
    /// Detected photon counts (raw intensity; integers unless blurred).
    Counts,
    /// `−ln(max(counts, 1) / N0)`: a noisy line integral, comparable with a DRR.
    #[default]
    NegLog,
}

/// How an image is exposed.
#[derive(Copy, Clone, Debug, PartialEq)]
pub struct XraySettings {
    /// Photons per pixel without attenuation, `N0` (finite, positive). Default 2000 (xreg).
    pub photons_per_pixel: f64,
    /// The seed of the image's photon noise.
    pub seed: u64,
    /// Draw Poisson counts (true, the default) or use the expected counts (false).
    pub noise: bool,
    /// Gaussian detector blur on the counts, σ in pixels (`None` or 0: no blur). The kernel
    /// has radius `⌈3σ⌉`, is normalised, and the image border is replicated.
    pub blur_sigma_px: Option<f64>,
    /// What the output pixels hold.
    pub output: XrayOutput,
}

impl Default for XraySettings {
    fn default() -> Self {
        Self {
            photons_per_pixel: 2000.0,
            seed: 0,
            noise: true,
            blur_sigma_px: None,
            output: XrayOutput::NegLog,
        }
    }
}

/// Why a simulation could not run.
#[derive(Debug, thiserror::Error)]
pub enum XrayError {
    /// `photons_per_pixel` is not finite and positive.
    #[error("photons per pixel {0} must be finite and positive")]
    BadPhotons(f64),
    /// The blur σ is negative or not finite.
    #[error("detector blur sigma {0} px must be finite and non-negative")]
    BadBlur(f64),
    /// The DRR step is not finite and positive.
    #[error("DRR step {0} mm must be finite and positive")]
    BadStep(f64),
    /// A deformation bound is negative or not finite.
    #[error("deformation bound {0} must be finite and non-negative")]
    BadBound(f64),
    /// The vertebra crops and their motions are not paired one to one.
    #[error("{crops} vertebra crops but {motions} motions")]
    CountMismatch {
        /// Crops given.
        crops: usize,
        /// Motions given.
        motions: usize,
    },
    /// A labelmap problem (grid mismatch, unknown structure).
    #[error(transparent)]
    Label(#[from] LabelError),
}

/// A group of objects rendered with one DRR step; [`simulate`] sums the groups, so the device
/// (fine voxels) can use a finer step than the anatomy.
#[derive(Copy, Clone, Debug)]
pub struct DrrLayer<'a> {
    /// The objects, summed in order.
    pub objects: &'a [DrrObject<'a>],
    /// How they are sampled.
    pub drr: DrrSettings,
}

/// Renders the layers' line integrals (summed in layer order, in `f32`) and exposes them
/// ([`expose`]).
///
/// # Errors
/// [`XrayError::BadStep`] for a layer's step, otherwise as [`expose`].
pub fn simulate(geometry: &CarmGeometry, layers: &[DrrLayer<'_>], settings: &XraySettings) -> Result<Image, XrayError> {
    validate(settings)?;
    let mut total = Image::zeros(geometry.width, geometry.height);
    for layer in layers {
        let step = layer.drr.step_mm;
        if !(step.is_finite() && step > 0.0) {
            return Err(XrayError::BadStep(step));
        }
        let img = render(geometry, layer.objects, &layer.drr);
        for (t, v) in total.pixels.iter_mut().zip(&img.pixels) {
            *t += *v;
        }
    }
    expose(&total, settings)
}

/// Exposes a line-integral image (module docs: `λ = N0·e^{−L}`, Poisson, blur, output). A NaN
/// line integral gives a NaN pixel and consumes no random number.
///
/// # Errors
/// [`XrayError::BadPhotons`] or [`XrayError::BadBlur`].
pub fn expose(line_integrals: &Image, settings: &XraySettings) -> Result<Image, XrayError> {
    validate(settings)?;
    let n0 = settings.photons_per_pixel;
    let (w, h) = (line_integrals.width, line_integrals.height);
    let mut counts = vec![0.0f64; w * h];
    if w > 0 {
        counts
            .par_chunks_mut(w)
            .zip(line_integrals.pixels.par_chunks(w))
            .enumerate()
            .for_each(|(v, (out, row))| {
                let mut rng = StdRng::seed_from_u64(row_seed(settings.seed, v));
                for (c, &l) in out.iter_mut().zip(row) {
                    let lambda = n0 * libm::exp(-f64::from(l));
                    *c = if !lambda.is_finite() {
                        f64::NAN
                    } else if settings.noise {
                        poisson(&mut rng, lambda)
                    } else {
                        lambda
                    };
                }
            });
    }
    if let Some(sigma) = settings.blur_sigma_px
        && sigma > 0.0
    {
        counts = gaussian_blur(&counts, w, h, sigma);
    }
    let pixels = counts
        .iter()
        .map(|&c| match settings.output {
            XrayOutput::Counts => c as f32,
            // `f64::max` would turn a NaN into the floor: keep it NaN.
            XrayOutput::NegLog if c.is_nan() => f32::NAN,
            XrayOutput::NegLog => (-libm::log(c.max(1.0) / n0)) as f32,
        })
        .collect();
    Ok(Image {
        width: w,
        height: h,
        pixels,
    })
}

fn validate(settings: &XraySettings) -> Result<(), XrayError> {
    let n0 = settings.photons_per_pixel;
    if !(n0.is_finite() && n0 > 0.0) {
        return Err(XrayError::BadPhotons(n0));
    }
    if let Some(s) = settings.blur_sigma_px
        && !(s.is_finite() && s >= 0.0)
    {
        return Err(XrayError::BadBlur(s));
    }
    Ok(())
}

/// The seed of row `v`'s generator (module docs).
fn row_seed(seed: u64, v: usize) -> u64 {
    splitmix64(seed.wrapping_add((v as u64).wrapping_add(1).wrapping_mul(0x9E37_79B9_7F4A_7C15)))
}

fn splitmix64(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// A Poisson deviate of mean `lambda` (finite, ≥ 0): Knuth's multiplication method for
/// `λ < 10`, Hörmann's PTRS ("The transformed rejection method for generating Poisson random
/// variables", Insurance: Mathematics and Economics 12, 1993) otherwise, as numpy's
/// `random_poisson`. All maths through `libm`.
pub fn poisson<R: Rng + ?Sized>(rng: &mut R, lambda: f64) -> f64 {
    if lambda <= 0.0 {
        return 0.0;
    }
    if lambda < 10.0 {
        let limit = libm::exp(-lambda);
        let mut k = 0.0;
        let mut prod = 1.0;
        loop {
            prod *= rng.random::<f64>();
            if prod > limit {
                k += 1.0;
            } else {
                return k;
            }
        }
    }
    let slam = libm::sqrt(lambda);
    let loglam = libm::log(lambda);
    let b = 0.931 + 2.53 * slam;
    let a = -0.059 + 0.02483 * b;
    let invalpha = 1.1239 + 1.1328 / (b - 3.4);
    let vr = 0.9277 - 3.6224 / (b - 2.0);
    loop {
        let u = rng.random::<f64>() - 0.5;
        let v = rng.random::<f64>();
        let us = 0.5 - u.abs();
        let k = libm::floor((2.0 * a / us + b) * u + lambda + 0.43);
        if us >= 0.07 && v <= vr {
            return k;
        }
        if k < 0.0 || k.is_nan() || (us < 0.013 && v > us) {
            continue;
        }
        let lhs = libm::log(v) + libm::log(invalpha) - libm::log(a / (us * us) + b);
        let rhs = -lambda + k * loglam - libm::lgamma(k + 1.0);
        if lhs <= rhs {
            return k;
        }
    }
}

/// Separable Gaussian blur (σ px, radius ⌈3σ⌉, replicated border), each output pixel summed in
/// a fixed order.
fn gaussian_blur(src: &[f64], w: usize, h: usize, sigma: f64) -> Vec<f64> {
    let r = libm::ceil(3.0 * sigma) as usize;
    let raw: Vec<f64> = (0..=2 * r)
        .map(|i| {
            let x = i as f64 - r as f64;
            libm::exp(-x * x / (2.0 * sigma * sigma))
        })
        .collect();
    let total: f64 = raw.iter().sum();
    let k: Vec<f64> = raw.iter().map(|v| v / total).collect();
    let clampi = |x: isize, n: usize| x.clamp(0, n as isize - 1) as usize;
    let mut tmp = vec![0.0; w * h];
    tmp.par_chunks_mut(w.max(1)).enumerate().for_each(|(y, out)| {
        for (x, o) in out.iter_mut().enumerate() {
            let mut s = 0.0;
            for (i, kv) in k.iter().enumerate() {
                let xx = clampi(x as isize + i as isize - r as isize, w);
                s += kv * src[y * w + xx];
            }
            *o = s;
        }
    });
    let mut out = vec![0.0; w * h];
    out.par_chunks_mut(w.max(1)).enumerate().for_each(|(y, row)| {
        for (x, o) in row.iter_mut().enumerate() {
            let mut s = 0.0;
            for (i, kv) in k.iter().enumerate() {
                let yy = clampi(y as isize + i as isize - r as isize, h);
                s += kv * tmp[yy * w + x];
            }
            *o = s;
        }
    });
    out
}

/// Bounds of the random spine deformation.
#[derive(Copy, Clone, Debug, PartialEq)]
pub struct SpineDeformation {
    /// Rotations about the vertebra's x, y, z axes are uniform in `±max_rotation_deg[a]`.
    /// Default ±5° each (paper §III-B1).
    pub max_rotation_deg: [f64; 3],
    /// Translations along the vertebra's x, y, z axes are uniform in `±max_translation_mm[a]`.
    /// Default 0 (the paper rotates only).
    pub max_translation_mm: [f64; 3],
}

impl Default for SpineDeformation {
    fn default() -> Self {
        Self {
            max_rotation_deg: [5.0; 3],
            max_translation_mm: [0.0; 3],
        }
    }
}

/// One vertebra's simulated intra-operative motion (module docs).
#[derive(Copy, Clone, Debug, PartialEq)]
pub struct VertebraMotion {
    /// The drawn angles about the vertebra's x, y, z axes (rad); the rotation is
    /// `R = Rz(z) · Ry(y) · Rx(x)` (nalgebra's `from_euler_angles(x, y, z)`).
    pub angles_rad: [f64; 3],
    /// The drawn translation along the vertebra's axes (mm).
    pub translation_mm: [f64; 3],
    /// `M`: the motion in the vertebra frame (rotation `R` about the centroid, then the
    /// translation), `T^CT_V' = T^CT_V · M`.
    pub local: Pose<Vertebra, Vertebra>,
    /// `D = T^CT_V · M · (T^CT_V)⁻¹`: pre-operative CT coordinates → deformed CT coordinates.
    pub moved_from_original: Pose<Ct, Ct>,
}

impl VertebraMotion {
    /// The pose to render the vertebra's crop (a volume in the CT frame) with:
    /// `carm_from_ct · D`.
    #[must_use]
    pub fn carm_from_crop(&self, carm_from_ct: Pose<Carm, Ct>) -> Pose<Carm, Ct> {
        carm_from_ct * self.moved_from_original
    }

    /// The vertebra's ground-truth pose in the view: `carm_from_ct · T^CT_V · M`.
    #[must_use]
    pub fn carm_from_vertebra(
        &self,
        carm_from_ct: Pose<Carm, Ct>,
        ct_from_vertebra: Pose<Ct, Vertebra>,
    ) -> Pose<Carm, Vertebra> {
        carm_from_ct * ct_from_vertebra * self.local
    }
}

/// Draws one motion per vertebra (in the order of `ct_from_vertebra`). For each vertebra the
/// generator gives, in this order, the x, y, z angles then the x, y, z translations, each
/// `max · (2u − 1)` with `u = rng.random::<f64>()` in `[0, 1)`.
///
/// # Errors
/// [`XrayError::BadBound`] for a negative or non-finite bound.
pub fn random_spine_deformation<R: Rng + ?Sized>(
    ct_from_vertebra: &[Pose<Ct, Vertebra>],
    bounds: &SpineDeformation,
    rng: &mut R,
) -> Result<Vec<VertebraMotion>, XrayError> {
    for &b in bounds.max_rotation_deg.iter().chain(&bounds.max_translation_mm) {
        if !(b.is_finite() && b >= 0.0) {
            return Err(XrayError::BadBound(b));
        }
    }
    let mut draw = |max: f64| max * (2.0 * rng.random::<f64>() - 1.0);
    Ok(ct_from_vertebra
        .iter()
        .map(|t| {
            let angles_rad = bounds.max_rotation_deg.map(|m| draw(m.to_radians()));
            let translation_mm = bounds.max_translation_mm.map(&mut draw);
            let local: Pose<Vertebra, Vertebra> = Pose::from_parts(
                Vector3::from(translation_mm),
                UnitQuaternion::from_euler_angles(angles_rad[0], angles_rad[1], angles_rad[2]),
            );
            VertebraMotion {
                angles_rad,
                translation_mm,
                local,
                moved_from_original: *t * local * t.inverse(),
            }
        })
        .collect())
}

/// The soft-tissue background: the attenuation volume with the voxels of the named structures
/// set to 0. With [`crate::labels::ObjectMask::Label`] crops of the same structures, the
/// background plus the crops put back in place is the original volume, voxel for voxel.
///
/// # Errors
/// [`LabelError::GridMismatch`] when the grids differ, [`LabelError::UnknownName`] for a name
/// not in `labels.table`.
pub fn soft_tissue_background(ct_mu: &Volume, labels: &LabelVolume, names: &[&str]) -> Result<Volume, LabelError> {
    labels.check_same_grid(ct_mu)?;
    let mut remove = vec![false; usize::from(u16::MAX) + 1];
    for &name in names {
        let id = labels
            .table
            .id(name)
            .ok_or_else(|| LabelError::UnknownName { name: name.to_owned() })?;
        remove[usize::from(id)] = true;
    }
    let data = ct_mu
        .data
        .par_iter()
        .zip(labels.data.par_iter())
        .map(|(&mu, &l)| if remove[usize::from(l)] { 0.0 } else { mu })
        .collect();
    Ok(Volume {
        dims: ct_mu.dims,
        spacing: ct_mu.spacing,
        frame_from_voxel: ct_mu.frame_from_voxel,
        data,
    })
}

/// The DRR objects of a deformed spine seen from `carm_from_ct`: the background (unmoved)
/// followed by each crop moved by its motion (`crops[m]` with `motions[m]`).
///
/// # Errors
/// [`XrayError::CountMismatch`] when the lists differ in length.
pub fn deformed_spine_objects<'a>(
    background: &'a Volume,
    crops: &'a [ObjectVolume],
    motions: &[VertebraMotion],
    carm_from_ct: Pose<Carm, Ct>,
) -> Result<Vec<DrrObject<'a>>, XrayError> {
    if crops.len() != motions.len() {
        return Err(XrayError::CountMismatch {
            crops: crops.len(),
            motions: motions.len(),
        });
    }
    let mut objects = Vec::with_capacity(crops.len() + 1);
    objects.push(DrrObject::new(background, carm_from_ct));
    for (crop, motion) in crops.iter().zip(motions) {
        objects.push(DrrObject::new(&crop.volume, motion.carm_from_crop(carm_from_ct)));
    }
    Ok(objects)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn poisson_mean_and_variance_match_lambda_on_both_branches() {
        let mut rng = StdRng::seed_from_u64(7);
        for lambda in [0.3, 3.0, 9.5, 10.0, 42.0, 1500.0] {
            let n = 40_000;
            let xs: Vec<f64> = (0..n).map(|_| poisson(&mut rng, lambda)).collect();
            let mean = xs.iter().sum::<f64>() / n as f64;
            let var = xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1) as f64;
            // 5 standard errors of the mean, 6% on the variance.
            assert!(
                (mean - lambda).abs() < 5.0 * (lambda / n as f64).sqrt(),
                "λ {lambda}: mean {mean}"
            );
            assert!((var / lambda - 1.0).abs() < 0.06, "λ {lambda}: variance {var}");
            assert!(xs.iter().all(|x| *x >= 0.0 && x.fract() == 0.0));
        }
        assert_eq!(poisson(&mut rng, 0.0), 0.0);
    }

    #[test]
    fn row_seeds_differ() {
        let a: Vec<u64> = (0..1000).map(|v| row_seed(1, v)).collect();
        let mut b = a.clone();
        b.sort_unstable();
        b.dedup();
        assert_eq!(a.len(), b.len());
        assert_ne!(row_seed(1, 0), row_seed(2, 0));
    }

    #[test]
    fn blur_keeps_a_flat_image_and_the_sum() {
        let w = 9;
        let h = 7;
        let flat = vec![3.0; w * h];
        assert!(gaussian_blur(&flat, w, h, 1.3).iter().all(|v| (v - 3.0).abs() < 1e-12));
        let mut spike = vec![0.0; 31 * 31];
        spike[15 * 31 + 15] = 1.0;
        let b = gaussian_blur(&spike, 31, 31, 1.5);
        assert!((b.iter().sum::<f64>() - 1.0).abs() < 1e-12);
        assert!(b[15 * 31 + 15] < 0.1);
    }
}
