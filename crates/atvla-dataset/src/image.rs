//! Camera frames as LeRobot stores them: u8, HWC, native resolution.

use crate::error::{DatasetError, Result};

#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ImageU8 {
    pub height: usize,
    pub width: usize,
    pub channels: usize,
    /// Row-major HWC.
    pub data: Vec<u8>,
}

impl ImageU8 {
    /// Decodes PNG (or JPEG) bytes to RGB; `what` names the frame for errors.
    pub fn decode(bytes: &[u8], what: impl Fn(String) -> DatasetError) -> Result<Self> {
        let img = image::load_from_memory(bytes)
            .map_err(|e| what(format!("cannot decode image: {e}")))?;
        let rgb = img.to_rgb8();
        Ok(Self {
            height: rgb.height() as usize,
            width: rgb.width() as usize,
            channels: 3,
            data: rgb.into_raw(),
        })
    }
}
