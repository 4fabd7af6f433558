//! The wire side of an embodiment: finds the embodiment's keys in a decoded msgpack-numpy request
//! and hands the values to [`atvla_embodiment::Embodiment`], which owns everything else (image
//! checks, state transform and normalisation, delta actions; see that crate's docs and presets).
//!
//! ```text
//! frame ─ peek image headers (size limit) ─ decode ─ look up keys ─ Embodiment::{to_rgb, state} ─▶ Observation
//! ModelOutput ─ Embodiment::actions ─▶ reply
//! ```

pub use atvla_embodiment::{ActionDtype, Actions};
use atvla_embodiment::{
    ElementType, Embodiment, EmbodimentError, ImageError, KeyPath, PixelData, StateError,
};
use serde_json::{Map, Value};

use crate::frame_peek;
use crate::msgpack_numpy::{ArrayData, CodecError, DType, Dict, Item, NdArray};
use crate::policy::{ModelOutput, Observation, PolicyError, RgbImage};

/// A request the server refuses (reported to the client; the server carries on).
#[derive(Debug, thiserror::Error)]
pub enum RequestError {
    /// The bytes are not valid msgpack-numpy.
    #[error(transparent)]
    Codec(#[from] CodecError),
    /// A required key is absent.
    #[error("missing key {key} (request has keys {present:?})")]
    MissingKey {
        /// The key.
        key: String,
        /// Keys of the map that was searched.
        present: Vec<String>,
    },
    /// A value has the wrong type, shape or content.
    #[error("{key}: {reason}")]
    Invalid {
        /// The key.
        key: String,
        /// What is wrong.
        reason: String,
    },
}

/// The embodiment's typed image errors travel as `Invalid` with the same message.
impl From<ImageError> for RequestError {
    fn from(e: ImageError) -> Self {
        RequestError::Invalid {
            key: e.key().to_string(),
            reason: e.reason(),
        }
    }
}

impl From<StateError> for RequestError {
    fn from(e: StateError) -> Self {
        RequestError::Invalid {
            key: e.keys().to_string(),
            reason: e.reason(),
        }
    }
}

impl RequestError {
    fn invalid(key: &KeyPath, reason: impl Into<String>) -> Self {
        RequestError::Invalid {
            key: key.to_string(),
            reason: reason.into(),
        }
    }
}

/// A prepared request: model input plus what the output mapping needs.
#[derive(Debug, Clone)]
pub struct Prepared {
    /// What the policy receives.
    pub input: Observation,
    /// The unnormalised state after the embodiment transform (delta actions are added to it).
    pub state: Vec<f64>,
}

/// An embodiment bound to the wire format.
#[derive(Debug, Clone)]
pub struct Adapter {
    embodiment: Embodiment,
}

impl From<Embodiment> for Adapter {
    fn from(embodiment: Embodiment) -> Self {
        Adapter { embodiment }
    }
}

impl Adapter {
    /// Wraps an embodiment.
    pub fn new(embodiment: Embodiment) -> Self {
        Adapter { embodiment }
    }

    /// A built-in embodiment preset (`libero`, `aloha`, `droid`).
    pub fn preset(name: &str) -> Result<Self, EmbodimentError> {
        Embodiment::preset(name).map(Adapter::new)
    }

    /// A preset name or an embodiment JSON file.
    pub fn load(name_or_path: &str) -> Result<Self, EmbodimentError> {
        Embodiment::load(name_or_path).map(Adapter::new)
    }

    /// The embodiment.
    pub fn embodiment(&self) -> &Embodiment {
        &self.embodiment
    }

    /// Metadata entries contributed by the embodiment.
    pub fn metadata(&self) -> Map<String, Value> {
        self.embodiment.spec().metadata.clone()
    }

    /// Checks every camera's image header in the raw frame (shape, size, dtype), before the frame is
    /// decoded, so an image over `image.max_image_pixels` is refused by name without its pixels being
    /// copied. Anything the peek cannot read is left to the decoder and [`Adapter::prepare`].
    pub fn check_frame(&self, frame: &[u8]) -> Result<(), RequestError> {
        let spec = self.embodiment.spec();
        for cam in &spec.cameras {
            let Some(h) = frame_peek::array_header(frame, &cam.key) else {
                continue;
            };
            let dtype = match DType::parse(&h.dtype) {
                Ok(d) => element_type(d),
                // The decoder names an unknown dtype itself.
                Err(_) => continue,
            };
            spec.image.check_header(&cam.key, &h.shape, &dtype)?;
        }
        Ok(())
    }

    /// Turns a decoded request into model input.
    pub fn prepare(&self, obs: &Dict) -> Result<Prepared, RequestError> {
        let spec = self.embodiment.spec();
        let mut images: Vec<Option<RgbImage>> = vec![None; spec.num_slots];
        for cam in &spec.cameras {
            match lookup(&cam.key, obs)? {
                Some(item) => images[cam.slot] = Some(self.image(&cam.key, item)?),
                None if cam.required => return Err(missing(&cam.key, obs)),
                None => {}
            }
        }

        let mut raw = Vec::with_capacity(spec.state.dim);
        for key in &spec.state.keys {
            let item = lookup(key, obs)?.ok_or_else(|| missing(key, obs))?;
            numbers(key, item, &mut raw)?;
        }
        let state = self.embodiment.state(raw)?;

        let prompt = match lookup(&spec.prompt.key, obs)? {
            Some(Item::Str(s)) => s.clone(),
            Some(Item::Bin(b)) => String::from_utf8(b.clone()).map_err(|_| {
                RequestError::invalid(&spec.prompt.key, "prompt bytes are not UTF-8")
            })?,
            Some(other) => {
                return Err(RequestError::invalid(
                    &spec.prompt.key,
                    format!("expected a str prompt, got {}", other.type_name()),
                ))
            }
            None => match &spec.prompt.default {
                Some(d) => d.clone(),
                None => return Err(missing(&spec.prompt.key, obs)),
            },
        };

        Ok(Prepared {
            input: Observation {
                images,
                state: state.model,
                prompt,
                // The openpi protocol carries no box.
                crop: None,
            },
            state: state.raw,
        })
    }

    /// Turns the model output into robot actions. Failures here are the policy's fault.
    pub fn finish(&self, out: &ModelOutput, state: &[f64]) -> Result<Actions, PolicyError> {
        self.embodiment
            .actions(&out.actions, out.horizon, out.action_dim, state)
            .map_err(PolicyError::inference)
    }

    fn image(&self, key: &KeyPath, item: &Item) -> Result<RgbImage, RequestError> {
        let arr = match item {
            Item::Array(a) => a,
            Item::Map(d) if d.looks_like_str_keyed_ndarray() => {
                return Err(RequestError::invalid(
                    key,
                    "ndarray map has str keys; msgpack-numpy needs bin keys (b'__ndarray__', b'data', …)",
                ))
            }
            other => {
                return Err(RequestError::invalid(
                    key,
                    format!("expected an image ndarray, got {}", other.type_name()),
                ))
            }
        };
        let spec = &self.embodiment.spec().image;
        let data = match arr.data() {
            ArrayData::U8(v) => PixelData::U8(v),
            ArrayData::F32(v) => PixelData::F32(v),
            ArrayData::F64(v) => PixelData::F64(v),
            _ => {
                // Shape errors first, then the dtype, as for the supported types.
                spec.check_header(key, arr.shape(), &element_type(arr.dtype()))?;
                return Err(RequestError::invalid(key, "unsupported image dtype"));
            }
        };
        Ok(spec.to_rgb(key, arr.shape(), data)?)
    }
}

fn element_type(d: DType) -> ElementType {
    match d {
        DType::U8 => ElementType::U8,
        DType::F32 => ElementType::F32,
        DType::F64 => ElementType::F64,
        other => ElementType::Other(other.numpy_str().to_string()),
    }
}

/// Looks a key up. `Ok(None)` when absent (or nil); an error when an intermediate is not a map.
fn lookup<'a>(key: &KeyPath, obs: &'a Dict) -> Result<Option<&'a Item>, RequestError> {
    let mut cur = obs;
    for (i, part) in key.0.iter().enumerate() {
        match cur.get(part) {
            None | Some(Item::Nil) => return Ok(None),
            Some(item) if i + 1 == key.0.len() => return Ok(Some(item)),
            Some(Item::Map(d)) => cur = d,
            Some(other) => {
                return Err(RequestError::Invalid {
                    key: key.prefix(i + 1).to_string(),
                    reason: format!("expected a map, got {}", other.type_name()),
                })
            }
        }
    }
    Ok(None)
}

fn numbers(key: &KeyPath, item: &Item, out: &mut Vec<f64>) -> Result<(), RequestError> {
    match item {
        Item::Array(a) => {
            if a.ndim() > 1 {
                return Err(RequestError::invalid(
                    key,
                    format!("expected a 1-D state array, got shape {:?}", a.shape()),
                ));
            }
            if a.dtype() == DType::Bool {
                return Err(RequestError::invalid(
                    key,
                    "state must be numeric, got a bool array",
                ));
            }
            out.extend(NdArray::to_f64_vec(a));
        }
        Item::Float(x) => out.push(*x),
        Item::Int(i) => out.push(*i as f64),
        Item::List(items) => {
            for it in items {
                match it {
                    Item::Float(x) => out.push(*x),
                    Item::Int(i) => out.push(*i as f64),
                    other => {
                        return Err(RequestError::invalid(
                            key,
                            format!("state list holds a {}", other.type_name()),
                        ))
                    }
                }
            }
        }
        Item::Map(d) if d.looks_like_str_keyed_ndarray() => {
            return Err(RequestError::invalid(
                key,
                "ndarray map has str keys; msgpack-numpy needs bin keys",
            ))
        }
        other => {
            return Err(RequestError::invalid(
                key,
                format!("expected a numeric array, got {}", other.type_name()),
            ))
        }
    }
    Ok(())
}

fn missing(key: &KeyPath, obs: &Dict) -> RequestError {
    // Report the keys of the innermost map that exists, which is where the client went wrong.
    let mut cur = obs;
    for part in &key.0[..key.0.len().saturating_sub(1)] {
        match cur.get(part) {
            Some(Item::Map(d)) => cur = d,
            _ => break,
        }
    }
    RequestError::MissingKey {
        key: key.to_string(),
        present: cur.str_keys(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::msgpack_numpy::NdArray;

    fn arr(shape: &[usize], data: ArrayData) -> Item {
        Item::Array(NdArray::new(shape.to_vec(), data).unwrap())
    }

    fn dict(pairs: Vec<(&str, Item)>) -> Dict {
        Dict(
            pairs
                .into_iter()
                .map(|(k, v)| (Item::Str(k.into()), v))
                .collect(),
        )
    }

    fn libero_obs(state: Vec<f64>) -> Dict {
        let img: Vec<u8> = (0..224 * 224 * 3).map(|i| (i % 256) as u8).collect();
        dict(vec![
            (
                "observation/image",
                arr(&[224, 224, 3], ArrayData::U8(img.clone())),
            ),
            (
                "observation/wrist_image",
                arr(&[224, 224, 3], ArrayData::U8(img)),
            ),
            (
                "observation/state",
                arr(&[state.len()], ArrayData::F64(state)),
            ),
            ("prompt", Item::Str("put the bowl on the plate".into())),
        ])
    }

    fn output(horizon: usize, dim: usize, fill: f32) -> ModelOutput {
        ModelOutput {
            actions: vec![fill; horizon * dim],
            horizon,
            action_dim: dim,
            diagnostics: Map::new(),
        }
    }

    #[test]
    fn libero_maps_slots_state_and_prompt() {
        let a = Adapter::preset("libero").unwrap();
        let p = a
            .prepare(&libero_obs(vec![1., 2., 3., 4., 5., 6., 7., 8.]))
            .unwrap();
        assert!(
            p.input.images[0].is_some()
                && p.input.images[1].is_some()
                && p.input.images[2].is_none()
        );
        assert_eq!(p.input.state, vec![1., 2., 3., 4., 5., 6., 7., 8.]);
        assert_eq!(p.input.prompt, "put the bowl on the plate");
        assert_eq!(p.input.images[0].as_ref().unwrap().data[..3], [0, 1, 2]);
    }

    #[test]
    fn libero_rejects_bad_requests_with_clear_messages() {
        let a = Adapter::preset("libero").unwrap();
        let mut obs = libero_obs(vec![0.; 8]);
        obs.0
            .retain(|(k, _)| k != &Item::Str("observation/wrist_image".into()));
        let e = a.prepare(&obs).unwrap_err().to_string();
        assert!(e.contains("missing key 'observation/wrist_image'"), "{e}");

        let e = a.prepare(&libero_obs(vec![0.; 7])).unwrap_err().to_string();
        assert!(e.contains("expected 8 state values, got 7"), "{e}");

        let e = a
            .prepare(&libero_obs(vec![0., f64::NAN, 0., 0., 0., 0., 0., 0.]))
            .unwrap_err()
            .to_string();
        assert!(e.contains("must be finite"), "{e}");

        let mut obs = libero_obs(vec![0.; 8]);
        obs.0[0].1 = arr(&[0, 256, 3], ArrayData::U8(vec![]));
        let e = a.prepare(&obs).unwrap_err().to_string();
        assert!(e.contains("'observation/image': empty image"), "{e}");

        let mut obs = libero_obs(vec![0.; 8]);
        obs.0[1].1 = arr(&[4, 4, 3], ArrayData::F32(vec![2.0; 48]));
        let e = a.prepare(&obs).unwrap_err().to_string();
        assert!(
            e.contains(
                "'observation/wrist_image': float image value 2 at index 0 is outside [0, 1]"
            ),
            "{e}"
        );

        let mut obs = libero_obs(vec![0.; 8]);
        obs.0[0].1 = arr(&[224, 224, 3], ArrayData::I32(vec![0; 224 * 224 * 3]));
        let e = a.prepare(&obs).unwrap_err().to_string();
        assert!(
            e.contains("'observation/image': unsupported image dtype <i4"),
            "{e}"
        );

        let mut obs = libero_obs(vec![0.; 8]);
        obs.0[0].1 = arr(&[224, 224], ArrayData::U8(vec![0; 224 * 224]));
        assert!(a.prepare(&obs).is_err());

        let mut obs = libero_obs(vec![0.; 8]);
        obs.0[3].1 = Item::Int(3);
        assert!(a
            .prepare(&obs)
            .unwrap_err()
            .to_string()
            .contains("expected a str prompt"));

        let mut obs = libero_obs(vec![0.; 8]);
        obs.0.pop();
        assert!(a
            .prepare(&obs)
            .unwrap_err()
            .to_string()
            .contains("missing key 'prompt'"));
    }

    #[test]
    fn converts_chw_and_float_images() {
        let a = Adapter::preset("libero").unwrap();
        let (h, w) = (224, 224);
        // CHW u8 with channel c holding value c+1.
        let mut chw = vec![0u8; 3 * h * w];
        for c in 0..3 {
            chw[c * h * w..(c + 1) * h * w].fill(c as u8 + 1);
        }
        let mut obs = libero_obs(vec![0.; 8]);
        obs.0[0].1 = arr(&[3, h, w], ArrayData::U8(chw));
        // Float HWC in [0, 1]: 0.5 → 127 (truncation, as numpy astype).
        obs.0[1].1 = arr(&[h, w, 3], ArrayData::F32(vec![0.5; h * w * 3]));
        let p = a.prepare(&obs).unwrap();
        let base = p.input.images[0].as_ref().unwrap();
        assert_eq!((base.height, base.width), (h, w));
        assert_eq!(&base.data[..6], &[1, 2, 3, 1, 2, 3]);
        assert!(p.input.images[1]
            .as_ref()
            .unwrap()
            .data
            .iter()
            .all(|&v| v == 127));
    }

    #[test]
    fn finish_rejects_bad_policy_output() {
        let a = Adapter::preset("libero").unwrap();
        assert!(
            a.finish(&output(4, 6, 0.0), &[0.; 8]).is_err(),
            "too few dims"
        );
        let mut o = output(4, 7, 0.0);
        o.actions.pop();
        assert!(a.finish(&o, &[0.; 8]).is_err(), "length mismatch");
        assert!(a.finish(&output(4, 7, f32::NAN), &[0.; 8]).is_err(), "NaN");
        assert!(a.finish(&output(0, 7, 0.0), &[0.; 8]).is_err(), "empty");
    }

    #[test]
    fn aloha_nested_keys_optional_cameras_and_adapt_to_pi() {
        let a = Adapter::preset("aloha").unwrap();
        let img = arr(&[3, 224, 224], ArrayData::U8(vec![7; 3 * 224 * 224]));
        let images = Item::Map(dict(vec![
            ("cam_high", img.clone()),
            ("cam_low", img.clone()),
            ("cam_right_wrist", img),
        ]));
        let mut state = vec![0.1; 14];
        state[6] = 0.5;
        state[13] = 0.5;
        let obs = dict(vec![
            ("images", images),
            ("state", arr(&[14], ArrayData::F64(state.clone()))),
        ]);
        let e = a.prepare(&obs).unwrap_err().to_string();
        assert!(e.contains("missing key 'prompt'"), "{e}");
        let mut obs = obs;
        obs.0
            .push((Item::Str("prompt".into()), Item::Str("fold".into())));
        let p = a.prepare(&obs).unwrap();
        assert!(
            p.input.images[0].is_some()
                && p.input.images[1].is_none()
                && p.input.images[2].is_some()
        );
        // Joint flips on dims 1, 2, 8, 9.
        assert_eq!(p.state[1], -0.1);
        assert_eq!(p.state[3], 0.1);
        assert_eq!(p.state[9], -0.1);
        assert!((p.state[6] - atvla_embodiment::aloha::gripper_to_angular(0.5)).abs() < 1e-15);
        // Reference value computed with numpy from openpi's _gripper_to_angular(0.5).
        assert!(
            (atvla_embodiment::aloha::gripper_to_angular(0.5) - -0.1400559217021429).abs() < 1e-12,
            "{}",
            atvla_embodiment::aloha::gripper_to_angular(0.5)
        );
        assert!(
            (atvla_embodiment::aloha::gripper_from_angular(0.0) - 0.5533778345878898).abs() < 1e-12
        );
        // Output: zeros + state on the joint dims (delta), then flip and gripper encode.
        let out = a.finish(&output(2, 32, 0.0), &p.state).unwrap();
        assert_eq!(out.dim, 14);
        assert!((out.data[1] - 0.1).abs() < 1e-6, "flip(-0.1 + 0) = 0.1");
        assert!(
            (out.data[6] - atvla_embodiment::aloha::gripper_from_angular(0.0)).abs() < 1e-12,
            "gripper is absolute"
        );
        let missing_high = dict(vec![
            ("images", Item::Map(Dict::default())),
            ("state", arr(&[14], ArrayData::F64(state))),
            ("prompt", Item::Str("x".into())),
        ]);
        let e = a.prepare(&missing_high).unwrap_err().to_string();
        assert!(
            e.contains("'images']['cam_high']") || e.contains("['cam_high']"),
            "{e}"
        );
    }

    #[test]
    fn droid_concatenates_state_keys_and_accepts_scalar_gripper() {
        let a = Adapter::preset("droid").unwrap();
        let img = arr(&[224, 224, 3], ArrayData::U8(vec![0; 224 * 224 * 3]));
        let obs = dict(vec![
            ("observation/exterior_image_1_left", img.clone()),
            ("observation/wrist_image_left", img),
            (
                "observation/joint_position",
                arr(&[7], ArrayData::F64(vec![1., 2., 3., 4., 5., 6., 7.])),
            ),
            ("observation/gripper_position", Item::Float(0.25)),
            ("prompt", Item::Bin(b"wipe".to_vec())),
        ]);
        let p = a.prepare(&obs).unwrap();
        assert_eq!(p.state, vec![1., 2., 3., 4., 5., 6., 7., 0.25]);
        assert_eq!(p.input.prompt, "wipe");
        let out = a.finish(&output(10, 32, 0.5), &p.state).unwrap();
        assert_eq!(out.dim, 8);
        assert!(
            out.data.iter().all(|&x| x == 0.5),
            "no stats, no delta: pass-through"
        );
    }

    #[test]
    fn full_resolution_frames_pass_through_unresized() {
        let a = Adapter::preset("libero").unwrap();
        let mut obs = libero_obs(vec![0.; 8]);
        let (h, w) = (256, 320);
        let px: Vec<u8> = (0..h * w * 3).map(|i| (i % 253) as u8).collect();
        obs.0[0].1 = arr(&[h, w, 3], ArrayData::U8(px.clone()));
        let p = a.prepare(&obs).unwrap();
        let base = p.input.images[0].as_ref().unwrap();
        assert_eq!((base.height, base.width), (h, w));
        assert_eq!(base.data, px, "the original pixels reach the policy");
    }

    #[test]
    fn oversized_image_header_is_refused_by_name_before_decoding() {
        use crate::msgpack_numpy::{decode_map, pack};
        use rmpv::Value;
        // The header claims 20000 × 20000 × 3; the payload is 16 bytes.
        let huge = Value::Map(vec![
            (Value::Binary(b"__ndarray__".to_vec()), Value::Boolean(true)),
            (Value::Binary(b"data".to_vec()), Value::Binary(vec![0; 16])),
            (Value::Binary(b"dtype".to_vec()), Value::from("|u1")),
            (
                Value::Binary(b"shape".to_vec()),
                Value::Array(vec![Value::from(20000), Value::from(20000), Value::from(3)]),
            ),
        ]);
        let frame = pack(&Value::Map(vec![
            (Value::from("observation/image"), huge),
            (Value::from("prompt"), Value::from("x")),
        ]));
        let a = Adapter::preset("libero").unwrap();
        let e = a.check_frame(&frame).unwrap_err();
        let RequestError::Invalid { key, reason } = &e else {
            panic!("{e:?}")
        };
        assert_eq!(key, "'observation/image'");
        assert!(
            reason.starts_with("image of 20000x20000 has more than the 16777216 pixels allowed"),
            "{reason}"
        );
        // Without the peek the decoder would refuse it too, but only as a length mismatch.
        assert!(decode_map(&frame).is_err());
        // A normal frame passes the peek.
        let ok = pack(&Value::Map(vec![(
            Value::from("observation/image"),
            crate::msgpack_numpy::ndarray_value(
                &NdArray::new(vec![256, 256, 3], ArrayData::U8(vec![0; 256 * 256 * 3])).unwrap(),
            ),
        )]));
        a.check_frame(&ok).unwrap();
    }
}
