//! Camera frames as LeRobot stores them: u8, HWC, native resolution ([`RgbImage`]).

use atvla_types::RgbImage;

use crate::error::{DatasetError, Result};

/// Decodes PNG (or JPEG) bytes to RGB; `what` names the frame for errors.
pub fn decode(bytes: &[u8], what: impl Fn(String) -> DatasetError) -> Result<RgbImage> {
    let img =
        image::load_from_memory(bytes).map_err(|e| what(format!("cannot decode image: {e}")))?;
    let rgb = img.to_rgb8();
    RgbImage::new(rgb.height() as usize, rgb.width() as usize, rgb.into_raw())
        .map_err(|e| what(e.to_string()))
}
