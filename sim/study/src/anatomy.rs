//! The study's anatomy: the example CT as attenuation, its vertebrae as objects, and the
//! soft-tissue background (the CT with those vertebrae removed) that simulated X-rays add
//! under the moved vertebrae.

use std::path::{Path, PathBuf};

use foramen_imaging::dicom_ct::read_ct;
use foramen_imaging::drr::PreparedVolume;
use foramen_imaging::labels::{EXAMPLE_CT_VERTEBRAE, HuToMu, LabelTable, LabelVolume, ObjectVolume, extract_objects};
use foramen_imaging::volume::Volume;
use foramen_imaging::xray::soft_tissue_background;
use foramen_registration::workflows::VertebraObject;

use crate::StudyError;

/// The CT crop margin around each vertebra's label (mm): room for the trilinear support.
pub const VERTEBRA_MARGIN_MM: f64 = 3.0;

/// The anatomy of the study.
#[derive(Debug)]
pub struct Anatomy {
    /// Where it was read from.
    pub dir: PathBuf,
    /// The CT minus the vertebrae (μ, mm⁻¹).
    pub background: Volume,
    /// The vertebrae, superior to inferior.
    pub vertebrae: Vec<ObjectVolume>,
    /// The background prepared for rendering.
    pub prepared_background: PreparedVolume,
    /// The vertebra crops prepared for rendering, in order.
    pub prepared: Vec<PreparedVolume>,
}

/// The default location of the example CT (`scripts/fetch-ct.sh` puts it there), overridden by
/// `FORAMEN_CT_DIR`.
#[must_use]
pub fn default_ct_dir() -> PathBuf {
    if let Some(d) = std::env::var_os("FORAMEN_CT_DIR") {
        return PathBuf::from(d);
    }
    PathBuf::from(".cache/diffdrr/example-ct")
}

impl Anatomy {
    /// Loads `cxr.nii.gz`, `mask.nii.gz` and `structures.csv` from `dir` and cuts out `names`
    /// (TotalSegmentator names; the example CT's vertebrae when empty).
    ///
    /// # Errors
    /// [`StudyError::Ct`] naming the file and the problem.
    pub fn load(dir: &Path, names: &[&str]) -> Result<Self, StudyError> {
        Self::load_with_ct(dir, &dir.join("cxr.nii.gz"), names)
    }

    /// [`Anatomy::load`] with the CT read from `ct` instead of `dir/cxr.nii.gz`: a NIfTI file
    /// or a folder holding one DICOM CT series ([`read_ct`]), on the grid of `dir`'s
    /// `mask.nii.gz`.
    ///
    /// # Errors
    /// [`StudyError::Ct`] naming the file and the problem.
    pub fn load_with_ct(dir: &Path, ct: &Path, names: &[&str]) -> Result<Self, StudyError> {
        let names: Vec<&str> = if names.is_empty() {
            EXAMPLE_CT_VERTEBRAE.to_vec()
        } else {
            names.to_vec()
        };
        let ct = read_ct(ct).map_err(|e| StudyError::Ct(e.to_string()))?;
        let mask_path = dir.join("mask.nii.gz");
        let labels =
            LabelVolume::read_nifti(&mask_path).map_err(|e| StudyError::Ct(format!("{}: {e}", mask_path.display())))?;
        let csv = dir.join("structures.csv");
        let table = LabelTable::read_csv(&csv).map_err(|e| StudyError::Ct(format!("{}: {e}", csv.display())))?;
        let labels = labels.with_table(table);
        let mu = HuToMu::default().apply(&ct);
        let vertebrae = extract_objects(&mu, &labels, &names, VERTEBRA_MARGIN_MM)
            .map_err(|e| StudyError::Ct(format!("{}: {e}", mask_path.display())))?;
        let background = soft_tissue_background(&mu, &labels, &names)
            .map_err(|e| StudyError::Ct(format!("{}: {e}", mask_path.display())))?;
        let prepared_background = PreparedVolume::new(&background);
        let prepared = vertebrae.iter().map(|v| PreparedVolume::new(&v.volume)).collect();
        Ok(Self {
            dir: dir.to_path_buf(),
            background,
            vertebrae,
            prepared_background,
            prepared,
        })
    }

    /// The vertebrae as registration objects.
    #[must_use]
    pub fn objects(&self) -> Vec<VertebraObject<'_>> {
        self.vertebrae
            .iter()
            .zip(&self.prepared)
            .map(|(v, p)| VertebraObject {
                volume: p,
                centroid: v.centroid_frame.origin(),
            })
            .collect()
    }
}
