//! Camera images as robots send them, turned into what the policy takes: HWC RGB `u8` at the
//! original resolution. The policy resizes with padding for the encoder and cuts refinement crops
//! from these original pixels (the paper's crop `I_t^crop` is taken from `I_t`, eq. aug-prefix), so
//! nothing here resizes.
//!
//! Accepted, like openpi's `_parse_image` (`openpi: src/openpi/policies/libero_policy.py`): `[H, W, 3]`
//! or `[3, H, W]`, `u8`, or float in [0, 1] converted as `(255 * x).astype(np.uint8)`. Unlike openpi,
//! floats outside [0, 1] and non-finite values are refused (numpy's cast of them is undefined), and
//! the size is checked from the array header alone ([`ImageSpec::check_header`]) before any pixel
//! is read or copied.

use serde::{Deserialize, Serialize};

use crate::key::KeyPath;

/// Default [`ImageSpec::max_image_pixels`]: 4096 × 4096 (a 48 MiB `u8` frame).
pub const DEFAULT_MAX_IMAGE_PIXELS: usize = 4096 * 4096;

/// Image memory layout of the request.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum ImageLayout {
    /// `[3, H, W]` when the first dim is 3 and the last is not, else `[H, W, 3]` (openpi's
    /// `_parse_image` checks `shape[0] == 3`).
    #[default]
    Auto,
    /// `[H, W, 3]` only.
    Hwc,
    /// `[3, H, W]` only.
    Chw,
}

/// Accepted image shapes and element types.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ImageSpec {
    /// Required `[height, width]`; `null` (the presets) accepts any size.
    #[serde(default)]
    pub height_width: Option<[usize; 2]>,
    /// Memory layout.
    #[serde(default)]
    pub layout: ImageLayout,
    /// Accept float images in [0, 1].
    #[serde(default = "yes")]
    pub allow_float: bool,
    /// Largest accepted `H × W` per image, checked from the header before the data is touched.
    #[serde(default = "default_max_pixels")]
    pub max_image_pixels: usize,
}

fn yes() -> bool {
    true
}

fn default_max_pixels() -> usize {
    DEFAULT_MAX_IMAGE_PIXELS
}

impl Default for ImageSpec {
    fn default() -> Self {
        ImageSpec {
            height_width: None,
            layout: ImageLayout::Auto,
            allow_float: true,
            max_image_pixels: DEFAULT_MAX_IMAGE_PIXELS,
        }
    }
}

/// Element type an array header declares.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum ElementType {
    /// `|u1`.
    U8,
    /// `<f4`.
    F32,
    /// `<f8`.
    F64,
    /// Anything else, by its numpy dtype string (refused).
    Other(String),
}

/// Borrowed pixel data in request layout (HWC or CHW, row-major).
#[derive(Debug, Clone, Copy)]
pub enum PixelData<'a> {
    /// `|u1` values.
    U8(&'a [u8]),
    /// `<f4` values.
    F32(&'a [f32]),
    /// `<f8` values.
    F64(&'a [f64]),
}

impl PixelData<'_> {
    fn element_type(&self) -> ElementType {
        match self {
            PixelData::U8(_) => ElementType::U8,
            PixelData::F32(_) => ElementType::F32,
            PixelData::F64(_) => ElementType::F64,
        }
    }

    fn len(&self) -> usize {
        match self {
            PixelData::U8(v) => v.len(),
            PixelData::F32(v) => v.len(),
            PixelData::F64(v) => v.len(),
        }
    }
}

/// Where an image's pixels are, as read from its header.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ImageGeometry {
    /// Rows.
    pub height: usize,
    /// Columns.
    pub width: usize,
    /// Whether the data is `[3, H, W]`.
    pub chw: bool,
}

pub use atvla_types::RgbImage;

/// Why an image was refused. Every variant names the request key.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ImageError {
    /// Not `[H, W, 3]` / `[3, H, W]`.
    Shape {
        /// Request key.
        key: String,
        /// What the layout allows.
        want: &'static str,
        /// The header's shape.
        shape: Vec<usize>,
    },
    /// A zero-sized dimension.
    Empty {
        /// Request key.
        key: String,
        /// The header's shape.
        shape: Vec<usize>,
    },
    /// More pixels than `max_image_pixels`.
    TooLarge {
        /// Request key.
        key: String,
        /// Rows.
        height: usize,
        /// Columns.
        width: usize,
        /// The limit.
        max: usize,
    },
    /// Not the embodiment's required size.
    WrongSize {
        /// Request key.
        key: String,
        /// `[height, width]` required by the spec.
        expected: [usize; 2],
        /// Rows.
        height: usize,
        /// Columns.
        width: usize,
    },
    /// An element type the spec does not accept.
    Dtype {
        /// Request key.
        key: String,
        /// The numpy dtype string.
        dtype: String,
        /// What is accepted.
        allowed: &'static str,
    },
    /// A float value outside [0, 1].
    FloatOutOfRange {
        /// Request key.
        key: String,
        /// The value.
        value: f64,
        /// Flat index in the request's layout.
        index: usize,
    },
    /// A NaN or infinite float.
    NonFinite {
        /// Request key.
        key: String,
        /// The value.
        value: f64,
        /// Flat index in the request's layout.
        index: usize,
    },
    /// The data does not hold `H × W × 3` values.
    DataLength {
        /// Request key.
        key: String,
        /// The header's shape.
        shape: Vec<usize>,
        /// `H × W × 3`.
        expected: usize,
        /// Values present.
        got: usize,
    },
}

impl ImageError {
    /// The request key of the refused image.
    pub fn key(&self) -> &str {
        match self {
            ImageError::Shape { key, .. }
            | ImageError::Empty { key, .. }
            | ImageError::TooLarge { key, .. }
            | ImageError::WrongSize { key, .. }
            | ImageError::Dtype { key, .. }
            | ImageError::FloatOutOfRange { key, .. }
            | ImageError::NonFinite { key, .. }
            | ImageError::DataLength { key, .. } => key,
        }
    }

    /// What is wrong, without the key.
    pub fn reason(&self) -> String {
        match self {
            ImageError::Shape { want, shape, .. } => {
                format!("expected a {want} RGB image, got shape {shape:?}")
            }
            ImageError::Empty { shape, .. } => format!("empty image, shape {shape:?}"),
            ImageError::TooLarge {
                height, width, max, ..
            } => format!(
                "image of {height}x{width} has more than the {max} pixels allowed (image.max_image_pixels); downscale on the client"
            ),
            ImageError::WrongSize {
                expected,
                height,
                width,
                ..
            } => format!(
                "expected a {}x{} image, got {height}x{width}",
                expected[0], expected[1]
            ),
            ImageError::Dtype { dtype, allowed, .. } => {
                format!("unsupported image dtype {dtype} (send {allowed})")
            }
            ImageError::FloatOutOfRange { value, index, .. } => format!(
                "float image value {value} at index {index} is outside [0, 1] (send |u1, or floats in [0, 1])"
            ),
            ImageError::NonFinite { value, index, .. } => {
                format!("float image value {value} at index {index} is not finite")
            }
            ImageError::DataLength {
                shape,
                expected,
                got,
                ..
            } => format!("image data has {got} values, shape {shape:?} needs {expected}"),
        }
    }
}

impl std::fmt::Display for ImageError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}: {}", self.key(), self.reason())
    }
}

impl ImageSpec {
    /// Checks an image from its header alone (shape and element type): layout, emptiness,
    /// `max_image_pixels`, required size, dtype. Cheap, and safe to call on a header whose data
    /// has not been read (or is not there).
    pub fn check_header(
        &self,
        key: &KeyPath,
        shape: &[usize],
        dtype: &ElementType,
    ) -> Result<ImageGeometry, ImageError> {
        let k = || key.to_string();
        let chw = match self.layout {
            ImageLayout::Hwc => false,
            ImageLayout::Chw => true,
            ImageLayout::Auto => shape.len() == 3 && shape[0] == 3 && shape[2] != 3,
        };
        let want = match self.layout {
            ImageLayout::Auto => "[H, W, 3] or [3, H, W]",
            ImageLayout::Hwc => "[H, W, 3]",
            ImageLayout::Chw => "[3, H, W]",
        };
        let channels = if chw { shape.first() } else { shape.get(2) };
        if shape.len() != 3 || channels != Some(&3) {
            return Err(ImageError::Shape {
                key: k(),
                want,
                shape: shape.to_vec(),
            });
        }
        let (height, width) = if chw {
            (shape[1], shape[2])
        } else {
            (shape[0], shape[1])
        };
        if height == 0 || width == 0 {
            return Err(ImageError::Empty {
                key: k(),
                shape: shape.to_vec(),
            });
        }
        if height
            .checked_mul(width)
            .is_none_or(|n| n > self.max_image_pixels)
        {
            return Err(ImageError::TooLarge {
                key: k(),
                height,
                width,
                max: self.max_image_pixels,
            });
        }
        if let Some(expected) = self.height_width {
            if [height, width] != expected {
                return Err(ImageError::WrongSize {
                    key: k(),
                    expected,
                    height,
                    width,
                });
            }
        }
        let ok = match dtype {
            ElementType::U8 => true,
            ElementType::F32 | ElementType::F64 => self.allow_float,
            ElementType::Other(_) => false,
        };
        if !ok {
            let name = match dtype {
                ElementType::U8 => "|u1",
                ElementType::F32 => "<f4",
                ElementType::F64 => "<f8",
                ElementType::Other(s) => s.as_str(),
            };
            return Err(ImageError::Dtype {
                key: k(),
                dtype: name.to_string(),
                allowed: if self.allow_float {
                    "|u1, or <f4 / <f8 in [0, 1]"
                } else {
                    "|u1"
                },
            });
        }
        Ok(ImageGeometry { height, width, chw })
    }

    /// Checks the header, then converts the pixels to HWC RGB `u8` at their resolution.
    pub fn to_rgb(
        &self,
        key: &KeyPath,
        shape: &[usize],
        data: PixelData<'_>,
    ) -> Result<RgbImage, ImageError> {
        let g = self.check_header(key, shape, &data.element_type())?;
        // check_header bounded H × W, so this cannot overflow.
        let expected = g.height * g.width * 3;
        if data.len() != expected {
            return Err(ImageError::DataLength {
                key: key.to_string(),
                shape: shape.to_vec(),
                expected,
                got: data.len(),
            });
        }
        let bytes = match data {
            PixelData::U8(v) => v.to_vec(),
            // numpy computes `255 * x` in the array's own precision before the cast.
            PixelData::F32(v) => float_to_u8(key, v, |x| x as f64, |x| (255.0f32 * x) as u8)?,
            PixelData::F64(v) => float_to_u8(key, v, |x| x, |x| (255.0 * x) as u8)?,
        };
        let data = if g.chw {
            chw_to_hwc(&bytes, g.height * g.width)
        } else {
            bytes
        };
        Ok(RgbImage {
            height: g.height,
            width: g.width,
            data,
        })
    }
}

/// `(255 · x).astype(uint8)` after checking every value is finite and in [0, 1] (so the cast,
/// which truncates toward zero, is defined).
fn float_to_u8<T: Copy>(
    key: &KeyPath,
    v: &[T],
    wide: impl Fn(T) -> f64,
    cast: impl Fn(T) -> u8,
) -> Result<Vec<u8>, ImageError> {
    let mut out = Vec::with_capacity(v.len());
    for (index, &x) in v.iter().enumerate() {
        let value = wide(x);
        if !value.is_finite() {
            return Err(ImageError::NonFinite {
                key: key.to_string(),
                value,
                index,
            });
        }
        if !(0.0..=1.0).contains(&value) {
            return Err(ImageError::FloatOutOfRange {
                key: key.to_string(),
                value,
                index,
            });
        }
        out.push(cast(x));
    }
    Ok(out)
}

/// `[3, H, W]` planes → `[H, W, 3]` interleaved.
fn chw_to_hwc(planes: &[u8], plane: usize) -> Vec<u8> {
    let mut out = vec![0u8; planes.len()];
    for (ch, src) in planes.chunks_exact(plane).enumerate() {
        for (p, &v) in src.iter().enumerate() {
            out[p * 3 + ch] = v;
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn key() -> KeyPath {
        KeyPath::key("observation/image")
    }

    #[test]
    fn accepts_any_size_hwc_u8_as_is() {
        let (h, w) = (256, 320);
        let data: Vec<u8> = (0..h * w * 3).map(|i| (i % 251) as u8).collect();
        let img = ImageSpec::default()
            .to_rgb(&key(), &[h, w, 3], PixelData::U8(&data))
            .unwrap();
        assert_eq!((img.height, img.width), (h, w));
        assert_eq!(img.data, data);
    }

    #[test]
    fn chw_is_interleaved_and_auto_detects_it() {
        let (h, w) = (2, 5);
        let mut chw = vec![0u8; 3 * h * w];
        for c in 0..3 {
            chw[c * h * w..(c + 1) * h * w].fill(c as u8 + 1);
        }
        let img = ImageSpec::default()
            .to_rgb(&key(), &[3, h, w], PixelData::U8(&chw))
            .unwrap();
        assert_eq!((img.height, img.width), (h, w));
        assert_eq!(&img.data[..6], &[1, 2, 3, 1, 2, 3]);
        // [3, W, 3] is ambiguous: auto reads it as HWC, an explicit chw layout as CHW.
        let sq = vec![0u8; 27];
        let auto = ImageSpec::default()
            .check_header(&key(), &[3, 3, 3], &ElementType::U8)
            .unwrap();
        assert!(!auto.chw);
        let chw_spec = ImageSpec {
            layout: ImageLayout::Chw,
            ..ImageSpec::default()
        };
        assert!(
            chw_spec
                .check_header(&key(), &[3, 3, 3], &ElementType::U8)
                .unwrap()
                .chw
        );
        assert!(chw_spec
            .to_rgb(&key(), &[3, 3, 3], PixelData::U8(&sq))
            .is_ok());
        let hwc_only = ImageSpec {
            layout: ImageLayout::Hwc,
            ..ImageSpec::default()
        };
        let e = hwc_only
            .check_header(&key(), &[3, 4, 5], &ElementType::U8)
            .unwrap_err();
        assert!(matches!(e, ImageError::Shape { .. }), "{e}");
    }

    #[test]
    fn floats_convert_like_numpy_astype() {
        // 0.5 → 127 (truncation), 1.0 → 255, 0.0 → 0; f32 arithmetic for f32 input.
        let v = [0.5f32, 1.0, 0.0, 0.999, 0.1, 0.2];
        let img = ImageSpec::default()
            .to_rgb(&key(), &[1, 2, 3], PixelData::F32(&v))
            .unwrap();
        let want: Vec<u8> = v.iter().map(|&x| (255.0f32 * x) as u8).collect();
        assert_eq!(img.data, want);
        assert_eq!(&img.data[..3], &[127, 255, 0]);
        let d = [0.5f64; 3];
        let img = ImageSpec::default()
            .to_rgb(&key(), &[1, 1, 3], PixelData::F64(&d))
            .unwrap();
        assert_eq!(img.data, vec![127; 3]);
    }

    #[test]
    fn float_above_one_is_refused_by_key_and_value() {
        let v = [0.5f32, 1.5, 0.0];
        let e = ImageSpec::default()
            .to_rgb(&key(), &[1, 1, 3], PixelData::F32(&v))
            .unwrap_err();
        assert_eq!(
            e,
            ImageError::FloatOutOfRange {
                key: "'observation/image'".into(),
                value: 1.5,
                index: 1
            }
        );
        let msg = e.to_string();
        assert!(
            msg.contains("'observation/image'") && msg.contains("1.5"),
            "{msg}"
        );
        let neg = [-0.25f64, 0.0, 0.0];
        assert!(matches!(
            ImageSpec::default().to_rgb(&key(), &[1, 1, 3], PixelData::F64(&neg)),
            Err(ImageError::FloatOutOfRange { index: 0, .. })
        ));
    }

    #[test]
    fn nan_is_refused_by_key() {
        let v = [0.5f32, 0.5, f32::NAN];
        let e = ImageSpec::default()
            .to_rgb(&key(), &[1, 1, 3], PixelData::F32(&v))
            .unwrap_err();
        assert!(matches!(e, ImageError::NonFinite { index: 2, .. }), "{e}");
        assert!(e.to_string().contains("'observation/image'"), "{e}");
        let inf = [f64::INFINITY, 0.0, 0.0];
        assert!(matches!(
            ImageSpec::default().to_rgb(&key(), &[1, 1, 3], PixelData::F64(&inf)),
            Err(ImageError::NonFinite { index: 0, .. })
        ));
    }

    #[test]
    fn zero_sized_image_is_refused() {
        for shape in [[0, 4, 3], [4, 0, 3], [3, 0, 5]] {
            let e = ImageSpec::default()
                .to_rgb(&key(), &shape, PixelData::U8(&[]))
                .unwrap_err();
            assert!(matches!(e, ImageError::Empty { .. }), "{shape:?}: {e}");
            assert!(e.to_string().contains("empty image"), "{e}");
        }
    }

    #[test]
    fn huge_header_is_refused_before_the_data_is_read() {
        // The header claims 20000 × 20000 × 3 (1.2 GB); the payload is 12 bytes. The size check runs
        // on the header, so the error is TooLarge (not a data-length error) and nothing is copied.
        let tiny = [0u8; 12];
        let e = ImageSpec::default()
            .to_rgb(&key(), &[20000, 20000, 3], PixelData::U8(&tiny))
            .unwrap_err();
        assert_eq!(
            e,
            ImageError::TooLarge {
                key: "'observation/image'".into(),
                height: 20000,
                width: 20000,
                max: DEFAULT_MAX_IMAGE_PIXELS
            }
        );
        assert!(e.to_string().contains("max_image_pixels"), "{e}");
        // Overflowing dimensions are refused the same way.
        assert!(matches!(
            ImageSpec::default().check_header(&key(), &[usize::MAX, 2, 3], &ElementType::U8),
            Err(ImageError::TooLarge { .. })
        ));
        // The limit is configurable.
        let small = ImageSpec {
            max_image_pixels: 100,
            ..ImageSpec::default()
        };
        assert!(small
            .check_header(&key(), &[10, 10, 3], &ElementType::U8)
            .is_ok());
        assert!(small
            .check_header(&key(), &[10, 11, 3], &ElementType::U8)
            .is_err());
    }

    #[test]
    fn dtype_required_size_and_length_errors() {
        let e = ImageSpec::default()
            .check_header(&key(), &[2, 2, 3], &ElementType::Other("<i8".into()))
            .unwrap_err();
        assert!(e.to_string().contains("unsupported image dtype <i8"), "{e}");
        let no_float = ImageSpec {
            allow_float: false,
            ..ImageSpec::default()
        };
        assert!(matches!(
            no_float.check_header(&key(), &[2, 2, 3], &ElementType::F32),
            Err(ImageError::Dtype { .. })
        ));
        let fixed = ImageSpec {
            height_width: Some([224, 224]),
            ..ImageSpec::default()
        };
        let e = fixed
            .check_header(&key(), &[256, 256, 3], &ElementType::U8)
            .unwrap_err();
        assert!(
            e.to_string()
                .contains("expected a 224x224 image, got 256x256"),
            "{e}"
        );
        let e = ImageSpec::default()
            .to_rgb(&key(), &[2, 2, 3], PixelData::U8(&[0; 11]))
            .unwrap_err();
        assert!(
            matches!(
                e,
                ImageError::DataLength {
                    expected: 12,
                    got: 11,
                    ..
                }
            ),
            "{e}"
        );
        let e = ImageSpec::default()
            .check_header(&key(), &[224, 224, 4], &ElementType::U8)
            .unwrap_err();
        assert!(matches!(e, ImageError::Shape { .. }), "{e}");
        assert!(ImageSpec::default()
            .check_header(&key(), &[224, 224], &ElementType::U8)
            .is_err());
    }
}
