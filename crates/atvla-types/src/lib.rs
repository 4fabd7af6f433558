//! The vocabulary at the bottom of the workspace: the types that cross crate boundaries, each
//! defined once, with no candle and no wire format, so the model (`atvla`), the server
//! (`atvla-serve`), the embodiments, the datasets, the simulator and training all speak them.
//!
//! - [`RgbImage`]: an 8-bit RGB image, HWC, at the resolution it was taken;
//! - [`PixelBox`]: an axis-aligned box in pixel-edge coordinates, with pi0's resize-with-pad
//!   geometry ([`ResizePad`]) that maps it between the original image and the model input, and
//!   the padded ground-truth crop ([`PixelBox::pad_clip`]);
//! - [`Mode`]: the paper's four variants (Tables 1–2);
//! - [`Observation`]: what the policy receives for one call (cameras, state, prompt, and an
//!   optional external crop);
//! - [`ActionReply`]: what it answers (a normalised action chunk and its diagnostics).

pub mod geometry;
pub mod image;
pub mod mode;
pub mod observation;

pub use geometry::{PixelBox, ResizePad, GT_PADDING};
pub use image::{RgbImage, CHANNELS};
pub use mode::{Mode, UnknownMode};
pub use observation::{ActionReply, ExternalCrop, Observation};

/// Why an image or a size was refused.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ShapeError {
    /// The buffer does not hold `height · width · 3` bytes.
    #[error("image buffer holds {got} bytes, {height}x{width}x3 needs {expected}")]
    Length {
        height: usize,
        width: usize,
        expected: usize,
        got: usize,
    },
    /// A zero-sized image or target.
    #[error("empty image or target size ({height}x{width})")]
    Empty { height: usize, width: usize },
    /// The aspect ratio is so extreme that one resized side truncates to zero.
    #[error("resizing {in_h}x{in_w} into {out_h}x{out_w} truncates a side to zero")]
    DegenerateResize {
        in_h: usize,
        in_w: usize,
        out_h: usize,
        out_w: usize,
    },
}
