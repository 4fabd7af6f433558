//! Trainable sets by name: which published parameter keys train, as patterns over LeRobot's
//! `model.paligemma_with_expert…` key names (the canonical names of `model::params`, without
//! LeRobot's leading `model.`).

use atvla::model::box_head::BOX_HEAD;
use atvla::model::crop_embedding::CROP_POS_MLP;
use atvla::Pi0Config;

const PALIGEMMA: &str = "paligemma_with_expert.paligemma.model";
const EXPERT: &str = "paligemma_with_expert.gemma_expert.model";

/// The towers that carry LoRA adapters.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Tower {
    Siglip,
    Gemma,
    Expert,
}

/// LoRA on the attention and MLP projections, `ΔW = (α/r)·B·A`.
#[derive(Debug, Clone, PartialEq)]
pub struct LoraSpec {
    pub rank: usize,
    pub alpha: f64,
    pub siglip: bool,
    pub gemma: bool,
    pub expert: bool,
}

impl Default for LoraSpec {
    /// Rank 32, `α = r` (scale 1), all three towers.
    fn default() -> Self {
        Self {
            rank: 32,
            alpha: 32.0,
            siglip: true,
            gemma: true,
            expert: true,
        }
    }
}

impl LoraSpec {
    /// `α / r`.
    pub fn scale(&self) -> f64 {
        self.alpha / self.rank as f64
    }

    pub fn covers(&self, tower: Tower) -> bool {
        match tower {
            Tower::Siglip => self.siglip,
            Tower::Gemma => self.gemma,
            Tower::Expert => self.expert,
        }
    }
}

/// Which parameter groups train in full (f32), and where LoRA adapters go.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct TrainableSpec {
    /// SigLIP's register tokens (`embeddings.register_tokens`).
    pub registers: bool,
    /// The last `N` SigLIP encoder blocks.
    pub last_siglip_blocks: usize,
    /// The multi-modal projector (SigLIP width → Gemma width).
    pub projector: bool,
    /// `state_proj`, `action_in_proj`, `action_out_proj`, `action_time_mlp_{in,out}`.
    pub action_head: bool,
    /// The crop-position MLP.
    pub crop_pos_mlp: bool,
    /// The box head of `L_cp` (`model::box_head`).
    pub box_head: bool,
    /// Every other parameter too (LeRobot's default PI0 fine-tune, `freeze_vision_encoder =
    /// false`, `train_expert_only = false`; and training a model from scratch).
    pub full: bool,
    /// With `full`: the vision tower stays frozen except the groups named above (LeRobot
    /// PI0's `freeze_vision_encoder = true`).
    pub freeze_vision: bool,
    pub lora: Option<LoraSpec>,
}

/// The full-training groups a key belongs to (the first that matches), if any.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Group {
    Registers,
    SiglipBlock,
    Projector,
    ActionHead,
    CropPosMlp,
    BoxHead,
    /// Whatever no named group claims, under [`TrainableSpec::full`].
    Full,
}

impl Group {
    pub fn name(self) -> &'static str {
        match self {
            Group::Registers => "registers",
            Group::SiglipBlock => "siglip_blocks",
            Group::Projector => "projector",
            Group::ActionHead => "action_head",
            Group::CropPosMlp => "crop_pos_mlp",
            Group::BoxHead => "box_head",
            Group::Full => "full",
        }
    }
}

/// The SigLIP encoder block index of `key`, if it is inside one.
fn siglip_block(key: &str) -> Option<usize> {
    let rest = key.strip_prefix(PALIGEMMA)?;
    let rest = rest.strip_prefix(".vision_tower.vision_model.encoder.layers.")?;
    rest.split('.').next()?.parse().ok()
}

/// The group `key` trains in under `spec`, or `None` for a frozen key.
pub fn group_of(spec: &TrainableSpec, cfg: &Pi0Config, key: &str) -> Option<Group> {
    let vision = format!("{PALIGEMMA}.vision_tower.vision_model");
    if spec.registers && key == format!("{vision}.embeddings.register_tokens") {
        return Some(Group::Registers);
    }
    if let Some(i) = siglip_block(key) {
        let first = cfg
            .vision
            .num_layers
            .saturating_sub(spec.last_siglip_blocks);
        if spec.last_siglip_blocks > 0 && i >= first {
            return Some(Group::SiglipBlock);
        }
        return (spec.full && !spec.freeze_vision).then_some(Group::Full);
    }
    if spec.projector && key.starts_with(&format!("{PALIGEMMA}.multi_modal_projector.")) {
        return Some(Group::Projector);
    }
    const HEAD: [&str; 5] = [
        "state_proj.",
        "action_in_proj.",
        "action_out_proj.",
        "action_time_mlp_in.",
        "action_time_mlp_out.",
    ];
    if spec.action_head && HEAD.iter().any(|h| key.starts_with(h)) {
        return Some(Group::ActionHead);
    }
    if spec.crop_pos_mlp && key.starts_with(&format!("{CROP_POS_MLP}.")) {
        return Some(Group::CropPosMlp);
    }
    if spec.box_head && key.starts_with(&format!("{BOX_HEAD}.")) {
        return Some(Group::BoxHead);
    }
    if spec.freeze_vision && key.starts_with(&format!("{vision}.")) {
        return None;
    }
    spec.full.then_some(Group::Full)
}

/// The projections LoRA adapts: attention (`q/k/v/o`) and MLP in every tower (SigLIP's
/// `out_proj`, `fc1`, `fc2`; Gemma's `gate/up/down_proj`). Returns the tower for a weight key
/// (`….weight`) that is such a projection.
pub fn lora_target(key: &str) -> Option<Tower> {
    let layer = key.strip_suffix(".weight")?;
    let leaf = layer.rsplit('.').take(2).collect::<Vec<_>>();
    let (leaf, parent) = (leaf.first()?, leaf.get(1)?);
    let tower = if layer.starts_with(&format!(
        "{PALIGEMMA}.vision_tower.vision_model.encoder.layers."
    )) {
        Tower::Siglip
    } else if layer.starts_with(&format!("{PALIGEMMA}.language_model.layers.")) {
        Tower::Gemma
    } else if layer.starts_with(&format!("{EXPERT}.layers.")) {
        Tower::Expert
    } else {
        return None;
    };
    let is_proj = matches!(
        (*parent, *leaf),
        (
            "self_attn",
            "q_proj" | "k_proj" | "v_proj" | "o_proj" | "out_proj"
        ) | ("mlp", "gate_proj" | "up_proj" | "down_proj" | "fc1" | "fc2")
    );
    is_proj.then_some(tower)
}

/// The keys of `keys` that get a LoRA adapter under `spec`, with their tower.
pub fn lora_keys<'k>(
    spec: &TrainableSpec,
    keys: impl IntoIterator<Item = &'k str>,
) -> Vec<(&'k str, Tower)> {
    let Some(lora) = &spec.lora else {
        return Vec::new();
    };
    keys.into_iter()
        .filter_map(|k| lora_target(k).filter(|t| lora.covers(*t)).map(|t| (k, t)))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    fn keys(cfg: &Pi0Config) -> Vec<String> {
        atvla::model::pi0::param_shapes(cfg, &Device::Cpu)
            .expect("tiny shapes")
            .into_iter()
            .map(|(k, _)| k)
            .collect()
    }

    #[test]
    fn nothing_trains_by_default() {
        let cfg = Pi0Config::tiny().with_registers(2);
        let spec = TrainableSpec::default();
        assert!(keys(&cfg)
            .iter()
            .all(|k| group_of(&spec, &cfg, k).is_none()));
        assert!(lora_keys(&spec, keys(&cfg).iter().map(String::as_str)).is_empty());
    }

    #[test]
    fn each_group_selects_exactly_its_keys() {
        let cfg = Pi0Config::tiny().with_registers(2);
        let all = keys(&cfg);
        let pick = |spec: &TrainableSpec| -> Vec<String> {
            all.iter()
                .filter(|k| group_of(spec, &cfg, k).is_some())
                .cloned()
                .collect()
        };
        let regs = pick(&TrainableSpec {
            registers: true,
            ..Default::default()
        });
        assert_eq!(
            regs,
            vec![format!(
                "{PALIGEMMA}.vision_tower.vision_model.embeddings.register_tokens"
            )]
        );

        let last = pick(&TrainableSpec {
            last_siglip_blocks: 1,
            ..Default::default()
        });
        let last_layer = cfg.vision.num_layers - 1;
        assert!(!last.is_empty());
        assert!(
            last.iter().all(|k| siglip_block(k) == Some(last_layer)),
            "{last:?}"
        );
        let n_block = all
            .iter()
            .filter(|k| siglip_block(k) == Some(last_layer))
            .count();
        assert_eq!(last.len(), n_block);

        let proj = pick(&TrainableSpec {
            projector: true,
            ..Default::default()
        });
        assert_eq!(proj.len(), 2, "{proj:?}");

        let head = pick(&TrainableSpec {
            action_head: true,
            ..Default::default()
        });
        assert_eq!(head.len(), 10, "{head:?}");
        assert!(head.iter().all(|k| !k.starts_with("paligemma_with_expert")));
    }

    #[test]
    fn lora_targets_cover_every_projection_of_each_switched_tower() {
        let cfg = Pi0Config::tiny();
        let all = keys(&cfg);
        let only_expert = TrainableSpec {
            lora: Some(LoraSpec {
                siglip: false,
                gemma: false,
                ..Default::default()
            }),
            ..Default::default()
        };
        let t = lora_keys(&only_expert, all.iter().map(String::as_str));
        // 7 projections (q, k, v, o, gate, up, down) per expert layer.
        assert_eq!(t.len(), 7 * cfg.expert.depth, "{t:?}");
        assert!(t
            .iter()
            .all(|(k, tw)| *tw == Tower::Expert && k.starts_with(EXPERT)));
        let every = TrainableSpec {
            lora: Some(LoraSpec::default()),
            ..Default::default()
        };
        let n = lora_keys(&every, all.iter().map(String::as_str)).len();
        // SigLIP: q, k, v, out_proj, fc1, fc2.
        assert_eq!(
            n,
            6 * cfg.vision.num_layers + 7 * cfg.llm.depth + 7 * cfg.expert.depth
        );
        assert!((LoraSpec::default().scale() - 1.0).abs() < 1e-15);
    }

    #[test]
    fn full_claims_every_key_the_named_groups_leave() {
        let cfg = Pi0Config::tiny().with_registers(2);
        let spec = TrainableSpec {
            registers: true,
            last_siglip_blocks: 1,
            full: true,
            ..Default::default()
        };
        let all = keys(&cfg);
        assert!(all.iter().all(|k| group_of(&spec, &cfg, k).is_some()));
        let reg = format!("{PALIGEMMA}.vision_tower.vision_model.embeddings.register_tokens");
        assert_eq!(group_of(&spec, &cfg, &reg), Some(Group::Registers));
        let first_block = all.iter().find(|k| siglip_block(k) == Some(0)).unwrap();
        assert_eq!(group_of(&spec, &cfg, first_block), Some(Group::Full));
        let last_block = all
            .iter()
            .find(|k| siglip_block(k) == Some(cfg.vision.num_layers - 1))
            .unwrap();
        assert_eq!(group_of(&spec, &cfg, last_block), Some(Group::SiglipBlock));
        let embed = all.iter().find(|k| k.contains("embed_tokens")).unwrap();
        assert_eq!(group_of(&spec, &cfg, embed), Some(Group::Full));
    }

    #[test]
    fn freezing_the_vision_tower_leaves_it_but_the_named_groups() {
        let cfg = Pi0Config::tiny().with_registers(2);
        let spec = TrainableSpec {
            registers: true,
            last_siglip_blocks: 1,
            full: true,
            freeze_vision: true,
            ..Default::default()
        };
        let vision = format!("{PALIGEMMA}.vision_tower.");
        let mut frozen = 0;
        for k in keys(&cfg) {
            let g = group_of(&spec, &cfg, &k);
            if !k.starts_with(&vision) {
                assert!(g.is_some(), "{k} outside the tower trains");
            } else if k.ends_with("register_tokens") {
                assert_eq!(g, Some(Group::Registers));
            } else if siglip_block(&k) == Some(cfg.vision.num_layers - 1) {
                assert_eq!(g, Some(Group::SiglipBlock));
            } else {
                assert_eq!(g, None, "{k} is frozen");
                frozen += 1;
            }
        }
        // The patch and position embeddings, the first blocks, the final LayerNorm.
        assert!(frozen > 4 * (cfg.vision.num_layers - 1));
    }
}
