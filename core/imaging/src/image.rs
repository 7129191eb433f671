//! Row-major `f32` images.

use serde::{Deserialize, Serialize};

/// A row-major single-channel `f32` image: pixel `(u, v)` (column, row) is `pixels[v * width + u]`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Image {
    /// Columns.
    pub width: usize,
    /// Rows.
    pub height: usize,
    /// Row-major pixels, `width * height` of them.
    pub pixels: Vec<f32>,
}

impl Image {
    /// A zero image.
    #[must_use]
    pub fn zeros(width: usize, height: usize) -> Self {
        Self {
            width,
            height,
            pixels: vec![0.0; width * height],
        }
    }

    /// An image from row-major pixels; `None` if the count does not match.
    #[must_use]
    pub fn from_pixels(width: usize, height: usize, pixels: Vec<f32>) -> Option<Self> {
        (pixels.len() == width * height).then_some(Self { width, height, pixels })
    }

    /// Pixel `(u, v)`; `None` outside.
    #[must_use]
    pub fn get(&self, u: usize, v: usize) -> Option<f32> {
        (u < self.width && v < self.height).then(|| self.pixels[v * self.width + u])
    }

    /// Mutable pixel `(u, v)`.
    ///
    /// # Panics
    /// If `(u, v)` is outside the image.
    pub fn at_mut(&mut self, u: usize, v: usize) -> &mut f32 {
        assert!(
            u < self.width && v < self.height,
            "pixel ({u}, {v}) outside {}x{}",
            self.width,
            self.height
        );
        &mut self.pixels[v * self.width + u]
    }
}
