//! The one image type: 8-bit RGB, row-major HWC (`data[(r · width + c) · 3 + ch]`), at the
//! resolution it was sent, recorded or rendered. The model resizes it for the encoder and cuts
//! crops from these pixels.

use crate::ShapeError;

/// Colour channels of every image (RGB).
pub const CHANNELS: usize = 3;

/// An RGB image, HWC `u8`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RgbImage {
    /// Rows.
    pub height: usize,
    /// Columns.
    pub width: usize,
    /// `height × width × 3` bytes, row-major, RGB interleaved.
    pub data: Vec<u8>,
}

impl RgbImage {
    /// Wraps HWC RGB bytes, checking that the image is not empty and the length matches.
    pub fn new(height: usize, width: usize, data: Vec<u8>) -> Result<Self, ShapeError> {
        let img = Self {
            height,
            width,
            data,
        };
        img.check()?;
        Ok(img)
    }

    /// Checks the invariant of [`Self::new`] (for images built field by field).
    pub fn check(&self) -> Result<(), ShapeError> {
        let (height, width) = (self.height, self.width);
        if height == 0 || width == 0 {
            return Err(ShapeError::Empty { height, width });
        }
        let expected = height
            .checked_mul(width)
            .and_then(|n| n.checked_mul(CHANNELS));
        if expected != Some(self.data.len()) {
            return Err(ShapeError::Length {
                height,
                width,
                expected: expected.unwrap_or(usize::MAX),
                got: self.data.len(),
            });
        }
        Ok(())
    }

    /// A constant-colour image.
    pub fn filled(height: usize, width: usize, rgb: [u8; 3]) -> Result<Self, ShapeError> {
        let n = height.saturating_mul(width).saturating_mul(CHANNELS);
        Self::new(height, width, rgb.iter().copied().cycle().take(n).collect())
    }

    /// Pixel `(r, c)`; panics outside the image, like slice indexing.
    pub fn pixel(&self, r: usize, c: usize) -> [u8; 3] {
        let i = (r * self.width + c) * CHANNELS;
        [self.data[i], self.data[i + 1], self.data[i + 2]]
    }

    /// Sets pixel `(r, c)`; panics outside the image, like slice indexing.
    pub fn set_pixel(&mut self, r: usize, c: usize, rgb: [u8; 3]) {
        let i = (r * self.width + c) * CHANNELS;
        self.data[i..i + CHANNELS].copy_from_slice(&rgb);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn new_checks_emptiness_and_length() {
        assert_eq!(
            RgbImage::new(0, 4, vec![]),
            Err(ShapeError::Empty {
                height: 0,
                width: 4
            })
        );
        assert_eq!(
            RgbImage::new(2, 3, vec![0; 17]),
            Err(ShapeError::Length {
                height: 2,
                width: 3,
                expected: 18,
                got: 17
            })
        );
        // An overflowing size is refused, not wrapped.
        assert!(matches!(
            RgbImage::new(usize::MAX, 2, vec![0; 6]),
            Err(ShapeError::Length { .. })
        ));
        let mut img = RgbImage::filled(2, 3, [1, 2, 3]).unwrap();
        assert_eq!(img.data.len(), 18);
        img.set_pixel(1, 2, [7, 8, 9]);
        assert_eq!(img.pixel(1, 2), [7, 8, 9]);
        assert_eq!(&img.data[15..18], &[7, 8, 9]);
        assert_eq!(img.pixel(0, 0), [1, 2, 3]);
    }
}
