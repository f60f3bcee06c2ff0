//! The places that name checkpoint keys agree: the spec table, loading, export and the LoRA map
//! (each module spells its key segments once, in its parameter table; these tests fail if a
//! row, the field order loading destructures, or an accessor drifts).

use std::collections::BTreeSet;

use burn::tensor::Device;
use unimem::model::event_head::{EventHead, EventHeadConfig};
use unimem::model::lora::{apply_lora, merge, save_adapters, LoraConfig};
use unimem::model::pi05::{Pi05, Pi05Config, EXPERT_PREFIX, LLM_PREFIX};
use unimem::model::weights::{ParamSpec, Weights};
use unimem::util::tensor_io::read_tensors;

/// Random weights for `specs` -> `build` -> `export` gives back every tensor under its own key,
/// value for value, and loading consumed every key it was given.
fn round_trip(specs: &[ParamSpec], build: impl FnOnce(&mut Weights) -> Weights) {
    let given = Weights::random(specs, 11);
    assert_eq!(given.len(), specs.len(), "duplicate keys in the spec table");
    let mut w = given.clone();
    let exported = build(&mut w);
    assert!(
        w.is_empty(),
        "loading left keys it was given: {:?}",
        w.map.keys().collect::<Vec<_>>()
    );
    let want: Vec<&String> = given.map.keys().collect();
    let got: Vec<&String> = exported.map.keys().collect();
    assert_eq!(
        got, want,
        "export writes other keys than the spec table declares"
    );
    for (k, v) in &given.map {
        // exact: loading and export only transpose/reshape
        assert!(
            exported.map[k] == *v,
            "{k}: export differs from what was loaded"
        );
    }
}

#[test]
fn spec_table_loading_and_export_agree_key_by_key() {
    let d = Device::flex();
    let cfg = Pi05Config::tiny();
    round_trip(&cfg.specs(), |w| {
        Pi05::from_weights(&cfg, w, &d).unwrap().export().unwrap()
    });
    let hc = EventHeadConfig::reference(cfg.gemma.width, 3);
    round_trip(&hc.spec_list(), |w| {
        let mut out = Weights::default();
        EventHead::from_weights(&hc, w, &d)
            .unwrap()
            .export(&mut out)
            .unwrap();
        out
    });
}

#[test]
fn lora_map_names_every_block_projection_by_its_checkpoint_key() {
    let d = Device::flex();
    let cfg = Pi05Config::tiny();
    let m = Pi05::random(&cfg, 3, &d).unwrap();
    let base = m.export().unwrap();
    let lora = LoraConfig {
        init_std: 0.1,
        ..LoraConfig::default()
    };
    let m = apply_lora(m, &lora).unwrap();
    let path = std::env::temp_dir().join(format!("unimem_keys_{}.safetensors", std::process::id()));
    save_adapters(&m, &path).unwrap();
    let file = read_tensors(&path).unwrap();
    let _ = std::fs::remove_file(&path);

    // the block projections, as this test spells them: `…layers.{i}.{self_attn|mlp}.*.weight`
    let projections: BTreeSet<String> = cfg
        .specs()
        .into_iter()
        .filter_map(|s| {
            let k = s.key.strip_suffix(".weight")?;
            let rest = [LLM_PREFIX, EXPERT_PREFIX]
                .iter()
                .find_map(|p| k.strip_prefix(&format!("{p}.layers.")))?;
            let (_, seg) = rest.split_once('.')?;
            (seg.starts_with("self_attn.") || seg.starts_with("mlp.")).then(|| k.to_string())
        })
        .collect();
    assert_eq!(projections.len(), 7 * (cfg.gemma.depth + cfg.expert.depth));
    let adapted: BTreeSet<String> = file
        .keys()
        .filter_map(|k| k.strip_suffix(".lora_a").map(str::to_string))
        .collect();
    assert_eq!(
        adapted, projections,
        "adapter keys vs block projection keys"
    );

    // each adapter sits on the weight its key names: merged = base + scale·(A·B)ᵀ there
    let merged = merge(m).export().unwrap();
    for k in &adapted {
        let (a, b) = (&file[&format!("{k}.lora_a")], &file[&format!("{k}.lora_b")]);
        let scale = file[&format!("{k}.lora_scale")].to_f32()[0];
        let (av, bv) = (a.to_f32(), b.to_f32());
        let wk = format!("{k}.weight");
        let (shape, w0) = &base.map[&wk];
        let (d_out, d_in, r) = (shape[0], shape[1], a.shape[1]);
        assert_eq!(a.shape, vec![d_in, r], "{k}.lora_a");
        assert_eq!(b.shape, vec![r, d_out], "{k}.lora_b");
        let w1 = &merged.map[&wk].1;
        for o in 0..d_out {
            for i in 0..d_in {
                let ab: f32 = (0..r).map(|j| av[i * r + j] * bv[j * d_out + o]).sum();
                let want = w0[o * d_in + i] + scale * ab;
                let got = w1[o * d_in + i];
                assert!((got - want).abs() < 1e-5, "{wk}[{o}, {i}]: {got} vs {want}");
            }
        }
    }
}
