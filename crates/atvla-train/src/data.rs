//! Dataset samples → training batches, through the same embodiment `atvla serve` uses, run
//! backwards: the server maps model actions to robot actions (unnormalise, add the state to the
//! delta dims, embodiment transform); training maps recorded robot actions to model space by the
//! exact inverse (openpi's `DeltaActions` then `Normalize`), so a checkpoint trained here is
//! served with the same `--embodiment` and the `norm_stats.json` written beside it.
//!
//! Keys: the key map renames dataset features to the embodiment's request keys; a nested request
//! key (`["images", "cam_high"]`) matches the mapped name with its parts joined by `/`
//! (`images/cam_high`).

use std::path::Path;
use std::sync::Arc;

use atvla::data::image::{resize_with_pad, RgbImage};
use atvla::data::tokenizer::PromptTokenizer;
use atvla::objective::{Batch, BatchSource};
use atvla_dataset::boxes::Boxes;
use atvla_dataset::chunk::DEFAULT_TOLERANCE_S;
use atvla_dataset::chunk::{chunk_delta_timestamps, delta_indices, query_indices};
use atvla_dataset::keymap::KeyMap;
use atvla_dataset::loader::{episode_split, Loader, LoaderConfig, LoaderState, Split};
use atvla_dataset::stats::OpenpiRunningStats;
use atvla_dataset::{LeRobotDataset, Sample};
use atvla_embodiment::{Embodiment, NormStats, Stats};
use candle_core::{Device, Tensor};

use crate::config::{DataConfig, KeyMapConfig, TrainConfig};
use crate::crops::RowRegion;
use crate::error::{Result, TrainError};

mod layout;
pub use layout::Layout;

/// The episode-disjoint train / calibration split of a run: `data.calibration_fraction` of the
/// episodes, chosen by a shuffle seeded with the run's `seed`.
pub fn run_split(ds: &LeRobotDataset, cfg: &TrainConfig) -> Result<Split> {
    Ok(episode_split(ds, cfg.data.calibration_fraction, cfg.seed)?)
}

/// The key map of `cfg` for `ds`: a preset, an inline map, or the preset whose keys `ds` has.
pub fn key_map(cfg: &DataConfig, ds: &LeRobotDataset) -> Result<KeyMap> {
    let m = match &cfg.key_map {
        None => KeyMap::detect(&ds.info)?,
        Some(KeyMapConfig::Inline(m)) => m.clone(),
        Some(KeyMapConfig::Preset(name)) => match name.as_str() {
            "lerobot-libero" => KeyMap::lerobot_libero(),
            "openpi-libero" => KeyMap::openpi_libero(),
            "lerobot-single-camera" => KeyMap::lerobot_single_camera(),
            other => {
                return Err(TrainError::Config(format!(
                    "data.key_map: unknown preset `{other}` (lerobot-libero, openpi-libero, \
                     lerobot-single-camera, or a \
                     map {{\"name\", \"keys\", \"action\"}})"
                )))
            }
        },
    };
    m.check(&ds.info)?;
    Ok(m)
}

/// openpi's `compute_norm_stats` over `rows` of `ds` through the embodiment's transforms: the
/// state after the embodiment transform, and the action chunks after `DeltaActions`, as openpi
/// computes them (`scripts/compute_norm_stats.py` runs the data transforms up to `Normalize`).
pub fn norm_stats(
    ds: &LeRobotDataset,
    layout: &Layout,
    emb: &Embodiment,
    rows: &[usize],
) -> Result<NormStats> {
    let (ad, actions) = ds
        .vectors
        .get(&layout.action_key)
        .ok_or_else(|| TrainError::Mismatch(format!("no action vector `{}`", layout.action_key)))?;
    let deltas = delta_indices(
        &layout.action_key,
        &chunk_delta_timestamps(layout.horizon, ds.fps()),
        ds.fps(),
        DEFAULT_TOLERANCE_S,
    )?;
    let (mut s_stats, mut a_stats) = (OpenpiRunningStats::default(), OpenpiRunningStats::default());
    let bad = |m: String| TrainError::Mismatch(format!("norm stats: {m}"));
    // Stats are taken before normalisation: drop any the embodiment carries.
    let raw_emb = emb.clone().with_norm_stats(NormStats::default())?;
    let mut chunk = Vec::with_capacity(layout.horizon * ad);
    for &i in rows {
        let ep = ds.episode(ds.episode_index[i])?;
        let state = raw_emb
            .state(layout.state_row(ds, i))
            .map_err(|e| bad(format!("row {i}: {}", e.reason())))?;
        let s32: Vec<f32> = state.raw.iter().map(|&x| x as f32).collect();
        s_stats.update(&s32, s32.len()).map_err(bad)?;
        let (q, _) = query_indices(ds.index[i], ep.from, ep.to, &deltas);
        chunk.clear();
        for r in q {
            let r = (r - ds.index[0]) as usize;
            chunk.extend(actions[r * ad..(r + 1) * ad].iter().map(|&x| x as f64));
        }
        let delta = raw_emb
            .delta_actions(&chunk, layout.horizon, &state.raw)
            .map_err(|e| bad(format!("row {i}: {e}")))?;
        let d32: Vec<f32> = delta.iter().map(|&x| x as f32).collect();
        a_stats.update(&d32, *ad).map_err(bad)?;
    }
    let to = |s: atvla_dataset::stats::NormStats| Stats {
        mean: s.mean,
        std: s.std,
        q01: Some(s.q01),
        q99: Some(s.q99),
    };
    Ok(NormStats {
        state: Some(to(s_stats.finish().map_err(bad)?)),
        actions: Some(to(a_stats.finish().map_err(bad)?)),
    })
}

/// One sample in model space.
#[derive(Debug, Clone)]
pub struct Row {
    /// Per slot: `[3, S, S]` in `[-1, 1]` (−1 where masked), and the mask.
    pub images: Vec<Vec<f32>>,
    pub image_masks: Vec<bool>,
    pub lang_tokens: Vec<u32>,
    pub lang_mask: Vec<bool>,
    /// Normalised, zero-padded to the model's width.
    pub state: Vec<f32>,
    /// `[H, max_action_dim]`, normalised, zero-padded.
    pub actions: Vec<f32>,
    pub action_is_pad: Vec<bool>,
    /// The crop branch's inputs, when the run has one ([`RowBuilder::regions`]).
    pub region: Option<RowRegion>,
}

/// Where the crop branch's boxes come from.
#[derive(Debug, Clone)]
pub struct RegionSource {
    pub boxes: Arc<Boxes>,
    /// The dataset camera key the boxes belong to, and its model camera slot.
    pub camera: String,
    pub slot: usize,
}

/// Turns samples into rows: images resized with padding (LeRobot `resize_with_pad`), the prompt
/// tokenised, state and actions through the embodiment.
pub struct RowBuilder {
    pub layout: Layout,
    pub embodiment: Embodiment,
    pub tokenizer: PromptTokenizer,
    pub image_size: usize,
    pub max_state_dim: usize,
    pub max_action_dim: usize,
    /// Keep each row's original frames and `b_gt` for the crop branch (`crate::crops`).
    pub regions: Option<RegionSource>,
}

/// Where a sample went wrong, for error messages.
fn sample_error(s: &Sample, m: String) -> TrainError {
    TrainError::Mismatch(format!(
        "sample {} (episode {}, frame {}): {m}",
        s.index, s.episode_index, s.frame_index
    ))
}

/// The recorded targets of one sample, through the embodiment.
#[derive(Debug, Clone)]
pub struct Targets {
    /// The state in both spaces ([`atvla_embodiment::State`]).
    pub state: atvla_embodiment::State,
    /// `[H, action_dim]` in model space (delta actions, normalised), not padded.
    pub actions: Vec<f32>,
    /// Per chunk step: past the episode's end (LeRobot `action_is_pad`).
    pub action_is_pad: Vec<bool>,
}

impl Layout {
    /// Per model camera slot: the sample's frame at its original size (`None`: masked).
    pub fn frames(&self, s: &Sample) -> Result<Vec<Option<RgbImage>>> {
        self.slots
            .iter()
            .map(|slot| {
                let Some(k) = slot else { return Ok(None) };
                let frame = s
                    .images
                    .get(k)
                    .and_then(|f| f.first())
                    .ok_or_else(|| sample_error(s, format!("camera `{k}` has no frame")))?;
                Ok(Some(frame.clone()))
            })
            .collect()
    }

    /// The sample's state and recorded action chunk in model space (the exact inverse of what
    /// `atvla serve` applies to the model's output).
    pub fn targets(&self, s: &Sample, emb: &Embodiment) -> Result<Targets> {
        let mut raw = Vec::with_capacity(self.state_dim);
        for k in &self.state_keys {
            let v = s
                .values
                .get(k)
                .ok_or_else(|| sample_error(s, format!("no state value `{k}`")))?;
            raw.extend(v.data.iter().map(|&x| x as f64));
        }
        let state = emb
            .state(raw)
            .map_err(|e| sample_error(s, format!("state: {}", e.reason())))?;
        let key = &self.action_key;
        let a = s
            .values
            .get(key)
            .ok_or_else(|| sample_error(s, format!("no action chunk `{key}`")))?;
        let h = self.horizon;
        if a.shape != [h, self.action_dim] {
            return Err(sample_error(
                s,
                format!(
                    "action chunk `{key}` is {:?}, expected [{h}, {}]",
                    a.shape, self.action_dim
                ),
            ));
        }
        let robot: Vec<f64> = a.data.iter().map(|&x| x as f64).collect();
        let actions = emb
            .actions_to_model(&robot, h, &state.raw)
            .map_err(|e| sample_error(s, format!("actions: {e}")))?;
        let action_is_pad = s
            .pads
            .get(&format!("{key}_is_pad"))
            .cloned()
            .unwrap_or_else(|| vec![false; h]);
        Ok(Targets {
            state,
            actions,
            action_is_pad,
        })
    }
}

impl RowBuilder {
    /// The keys of `s` are the dataset's (the key map is applied by [`Layout`]).
    pub fn row(&self, s: &Sample) -> Result<Row> {
        let what = |m: String| sample_error(s, m);
        let px = self.image_size;
        let mut images = Vec::with_capacity(self.layout.slots.len());
        let mut masks = Vec::with_capacity(self.layout.slots.len());
        let mut originals = Vec::with_capacity(self.layout.slots.len());
        let mut geoms = Vec::with_capacity(self.layout.slots.len());
        for (slot, frame) in self.layout.frames(s)?.into_iter().enumerate() {
            match frame {
                Some(img) => {
                    let (f, g) = resize_with_pad(&img, px, px).map_err(|e| {
                        what(format!(
                            "camera `{}`: {e}",
                            self.layout.slots[slot].as_deref().unwrap_or("?")
                        ))
                    })?;
                    images.push(f.data);
                    masks.push(true);
                    geoms.push(Some(g));
                    originals.push(self.regions.is_some().then_some(img));
                }
                None => {
                    images.push(vec![-1.0; 3 * px * px]);
                    masks.push(false);
                    geoms.push(None);
                    originals.push(None);
                }
            }
        }
        let Targets {
            state,
            actions: model,
            action_is_pad: pads,
        } = self.layout.targets(s, &self.embodiment)?;
        let h = self.layout.horizon;
        let ad = self.layout.action_dim;
        let mut actions = vec![0f32; h * self.max_action_dim];
        for (t, row) in model.chunks_exact(ad).enumerate() {
            actions[t * self.max_action_dim..t * self.max_action_dim + ad].copy_from_slice(row);
        }
        let mut st = state.model.clone();
        st.resize(self.max_state_dim, 0.0);
        let p = self
            .tokenizer
            .encode(&s.task)
            .map_err(|e| what(format!("prompt {:?}: {e}", s.task)))?;
        let region = match &self.regions {
            None => None,
            Some(src) => {
                let geom = geoms.get(src.slot).copied().flatten().ok_or_else(|| {
                    what(format!("the crop camera `{}` has no frame", src.camera))
                })?;
                let gt = src.boxes.get(s.episode_index, s.frame_index, &src.camera);
                Some(RowRegion {
                    frames: originals,
                    geom,
                    gt,
                    detail: src
                        .boxes
                        .get_detail(s.episode_index, s.frame_index, &src.camera),
                    state: state.model.clone(),
                    prompt: s.task.clone(),
                })
            }
        };
        Ok(Row {
            images,
            image_masks: masks,
            lang_tokens: p.ids,
            lang_mask: p.mask,
            state: st,
            actions,
            action_is_pad: pads,
            region,
        })
    }

    /// Stacks rows into a batch on `device`.
    pub fn batch(&self, rows: Vec<Row>, device: &Device) -> Result<Batch> {
        let b = rows.len();
        let cams = self.layout.slots.len();
        let px = self.image_size;
        let h = self.layout.horizon;
        let mut images = Vec::with_capacity(b * cams * 3 * px * px);
        let mut state = Vec::with_capacity(b * self.max_state_dim);
        let mut actions = Vec::with_capacity(b * h * self.max_action_dim);
        let mut out = Batch {
            images: Tensor::zeros(1, candle_core::DType::F32, device)?,
            image_masks: Vec::with_capacity(b),
            lang_tokens: Vec::with_capacity(b),
            lang_masks: Vec::with_capacity(b),
            state: Tensor::zeros(1, candle_core::DType::F32, device)?,
            actions: Tensor::zeros(1, candle_core::DType::F32, device)?,
            action_is_pad: Vec::with_capacity(b),
            action_dim: self.layout.action_dim,
            noise: None,
            time: None,
            crop: None,
            grounding: Vec::new(),
        };
        for r in rows {
            for im in &r.images {
                images.extend_from_slice(im);
            }
            state.extend_from_slice(&r.state);
            actions.extend_from_slice(&r.actions);
            out.image_masks.push(r.image_masks);
            out.lang_tokens.push(r.lang_tokens);
            out.lang_masks.push(r.lang_mask);
            out.action_is_pad.push(r.action_is_pad);
        }
        out.images = Tensor::from_vec(images, (b, cams, 3, px, px), device)?;
        out.state = Tensor::from_vec(state, (b, self.max_state_dim), device)?;
        out.actions = Tensor::from_vec(actions, (b, h, self.max_action_dim), device)?;
        Ok(out)
    }
}

/// Batches from a LeRobot dataset, in the loader's seeded order. The position is the number of
/// samples handed out; `seek` restarts the loader there, so a resumed run reads exactly the
/// samples the uninterrupted run would have.
pub struct DatasetSource {
    ds: Arc<LeRobotDataset>,
    /// Shared with the loader's workers, which build each row where its sample was loaded.
    pub rows: Arc<RowBuilder>,
    indices: Vec<usize>,
    loader_cfg: LoaderConfig,
    loader: Option<Loader<Result<Row>>>,
    consumed: u64,
    batch_size: usize,
    device: Device,
}

impl DatasetSource {
    pub fn new(
        ds: Arc<LeRobotDataset>,
        rows: RowBuilder,
        indices: Vec<usize>,
        cfg: &DataConfig,
        seed: u64,
        batch_size: usize,
        device: Device,
    ) -> Result<Self> {
        if indices.is_empty() {
            return Err(TrainError::Mismatch("no training samples".into()));
        }
        let loader_cfg = LoaderConfig {
            spec: rows.layout.sample_spec(ds.fps()),
            workers: cfg.workers,
            queue: cfg.queue,
            seed,
            shuffle: cfg.shuffle,
        };
        Ok(Self {
            ds,
            rows: Arc::new(rows),
            indices,
            loader_cfg,
            loader: None,
            consumed: 0,
            batch_size,
            device,
        })
    }

    /// Samples in one epoch.
    pub fn epoch_len(&self) -> usize {
        self.indices.len()
    }

    /// The batch of dataset rows `indices` (in that order), built as training builds its batches.
    pub fn batch_of(&self, indices: &[usize]) -> Result<Batch> {
        self.rows.batch(self.rows_of(indices)?, &self.device)
    }

    /// The rows of dataset rows `indices` (in that order).
    pub fn rows_of(&self, indices: &[usize]) -> Result<Vec<Row>> {
        indices
            .iter()
            .map(|&i| self.rows.row(&self.ds.get(i, &self.loader_cfg.spec)?))
            .collect()
    }

    /// The loader's state at the current position.
    pub fn loader_state(&self) -> LoaderState {
        let len = self.indices.len() as u64;
        LoaderState {
            epoch: self.consumed / len,
            position: (self.consumed % len) as usize,
        }
    }

    fn loader(&mut self) -> Result<&mut Loader<Result<Row>>> {
        if self.loader.is_none() {
            let rows = self.rows.clone();
            self.loader = Some(Loader::mapped(
                self.ds.clone(),
                self.indices.clone(),
                self.loader_cfg.clone(),
                self.loader_state(),
                move |s| rows.row(&s?),
            )?);
        }
        self.loader
            .as_mut()
            .ok_or_else(|| TrainError::Config("loader did not start".into()))
    }
}

impl DatasetSource {
    /// The next micro-batch's rows, in the loader's order.
    pub fn next_rows(&mut self) -> Result<Vec<Row>> {
        let mut rows = Vec::with_capacity(self.batch_size);
        for _ in 0..self.batch_size {
            let row = self
                .loader()?
                .next()
                .ok_or_else(|| TrainError::Config("the sample loader stopped".into()))??;
            rows.push(row);
            self.consumed += 1;
        }
        Ok(rows)
    }

    pub fn device(&self) -> &Device {
        &self.device
    }
}

impl BatchSource for DatasetSource {
    fn next_batch(&mut self) -> atvla::Result<Batch> {
        let rows = self
            .next_rows()
            .map_err(|e| atvla::Error::Input(e.to_string()))?;
        self.rows
            .batch(rows, &self.device)
            .map_err(|e| atvla::Error::Input(e.to_string()))
    }

    fn position(&self) -> u64 {
        self.consumed
    }

    fn seek(&mut self, position: u64) -> atvla::Result<()> {
        self.loader = None;
        self.consumed = position;
        Ok(())
    }
}

/// The tokenizer for `checkpoint`: `explicit`, else `tokenizer.json` beside the weights.
pub fn tokenizer_path(checkpoint: &Path, explicit: Option<&Path>) -> Result<std::path::PathBuf> {
    if let Some(p) = explicit {
        return Ok(p.to_path_buf());
    }
    let p = checkpoint.join("tokenizer.json");
    if p.is_file() {
        return Ok(p);
    }
    Err(TrainError::Config(format!(
        "no tokenizer: {} has no tokenizer.json; pass --tokenizer (PaliGemma's tokenizer.json)",
        checkpoint.display()
    )))
}
