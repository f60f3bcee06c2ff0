//! Prompt building on the real SentencePiece-BPE tokenizer fixture (special ids read from it).

use std::path::Path;

use unimem::model::prompt::{discretize_state, pi05_text, PromptBuilder, PromptConfig};

fn fixture() -> std::path::PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/tokenizers/sentencepiece-bpe-32k.tokenizer.json")
}

#[test]
fn state_bins_follow_numpy_digitize() {
    // bins = linspace(-1, 1, 257)[:-1]; digitize(x, bins) - 1
    let s = [
        -1.0, -0.99, 0.0, 0.5, 0.9921875, 0.99, 1.0, 1.5, -1.2, -0.9921875,
    ];
    assert_eq!(
        discretize_state(&s),
        vec![0, 1, 128, 192, 255, 254, 255, 255, -1, 1]
    );
    assert_eq!(
        pi05_text("  pick_up the\ncup ", &[0.0, -1.0]),
        "Task: pick up the cup, State: 128 0;\nAction: "
    );
}

#[test]
fn pi05_prompt_ids_padding_and_mask() {
    let b = PromptBuilder::from_file(
        &fixture(),
        PromptConfig {
            max_len: 48,
            ..Default::default()
        },
    )
    .unwrap();
    let tok = b.tokenizer();
    let bos = tok.token_to_id("<s>").unwrap();
    assert_eq!(b.bos_id(), bos);
    let p = b
        .build("put the bowl_on the plate", Some(&[0.0, 0.5, -1.0]))
        .unwrap();
    assert_eq!(
        p.text,
        "Task: put the bowl on the plate, State: 128 192 0;\nAction: "
    );
    assert_eq!(p.ids.len(), 48);
    assert_eq!(p.mask.len(), 48);
    let n = p.mask.iter().filter(|&&m| m).count();
    assert!(p.mask[..n].iter().all(|&m| m) && p.mask[n..].iter().all(|&m| !m));
    assert!(p.ids[n..].iter().all(|&i| i == 0), "padding must be id 0");
    assert_eq!(p.ids[0], bos);
    assert!(!p.ids[1..n].contains(&bos), "only one BOS");
    let pieces: Vec<String> = p.ids[1..n]
        .iter()
        .map(|&i| tok.id_to_token(i).unwrap())
        .collect();
    // SentencePiece pieces of the prompt (dummy prefix on the first word, digits, byte-fallback newline)
    assert_eq!(pieces[0], "▁Task");
    assert_eq!(pieces[1], ":");
    assert!(pieces.contains(&"▁State".to_string()));
    assert!(pieces.contains(&"<0x0A>".to_string()), "{pieces:?}");
    assert!(
        pieces.contains(&"Action".to_string()) || pieces.contains(&"▁Action".to_string()),
        "{pieces:?}"
    );
    // pieces join back to the text (▁ = space, dummy prefix dropped)
    let joined: String = pieces
        .iter()
        .map(|s| {
            if s == "<0x0A>" {
                "\n".to_string()
            } else {
                s.replace('▁', " ")
            }
        })
        .collect();
    assert_eq!(joined.trim_start(), p.text);
    assert!(!p.truncated);
}

#[test]
fn pi0_format_for_libero_has_no_state_and_separate_newline() {
    let b = PromptBuilder::from_file(
        &fixture(),
        PromptConfig {
            max_len: 16,
            discrete_state: false,
            ..Default::default()
        },
    )
    .unwrap();
    let tok = b.tokenizer();
    let p = b.build("open the drawer", None).unwrap();
    let body = tok
        .encode("open the drawer", false)
        .unwrap()
        .get_ids()
        .to_vec();
    let nl = tok.encode("\n", false).unwrap().get_ids().to_vec();
    let mut want = vec![b.bos_id()];
    want.extend(&body);
    want.extend(&nl);
    let n = want.len();
    assert_eq!(&p.ids[..n], &want[..]);
    assert!(p.ids[n..].iter().all(|&i| i == 0));
    assert_eq!(p.mask.iter().filter(|&&m| m).count(), n);
    assert!(!tok.decode(&p.ids[..n], true).unwrap().contains("State"));
}

#[test]
fn long_prompts_are_truncated_and_flagged() {
    let b = PromptBuilder::from_file(
        &fixture(),
        PromptConfig {
            max_len: 10,
            ..Default::default()
        },
    )
    .unwrap();
    let p = b
        .build(
            "a very long task description that will not fit",
            Some(&[0.1; 8]),
        )
        .unwrap();
    assert!(p.truncated);
    assert_eq!(p.ids.len(), 10);
    assert!(p.mask.iter().all(|&m| m));
    // pi05 format without a state is an error, not a panic
    assert!(b.build("x", None).is_err());
    assert!(PromptBuilder::from_file(
        Path::new("/nonexistent/tokenizer.json"),
        PromptConfig::default()
    )
    .is_err());
}

#[test]
fn prompt_feeds_the_model_and_padding_is_inert() {
    use burn::tensor::{Device, Tensor};
    use rand::SeedableRng;
    use unimem::model::flow::{sample_actions, sample_noise};
    use unimem::model::pi05::{inputs_from_host, Pi05, Pi05Config};
    let d = Device::flex();
    let mut cfg = Pi05Config::tiny();
    cfg.max_token_len = 40;
    assert!(!Pi05Config::pi05_libero().prompt_config().discrete_state);
    assert_eq!(Pi05Config::pi05_base().prompt_config().max_len, 200);
    let b = PromptBuilder::from_file(&fixture(), cfg.prompt_config()).unwrap();
    cfg.gemma.vocab = b.tokenizer().get_vocab_size(true);
    let m = Pi05::random(&cfg, 3, &d).unwrap();
    let p = b
        .build("stack the red block", Some(&[0.2, -0.4, 0.9]))
        .unwrap();
    let s = cfg.siglip.image_size;
    let n = cfg.num_cameras * 3 * s * s;
    let images: Vec<f32> = (0..n)
        .map(|i| ((i * 7919) % 255) as f32 / 127.5 - 1.0)
        .collect();
    let run = |ids: Vec<u32>| -> Vec<f32> {
        let inp = inputs_from_host(
            images.clone(),
            [1, cfg.num_cameras, 3, s, s],
            vec![vec![true, true, false]],
            &[ids],
            vec![p.mask.clone()],
            &d,
        )
        .unwrap();
        let noise: Tensor<3> = sample_noise(
            &mut rand_chacha::ChaCha8Rng::seed_from_u64(1),
            [1, cfg.action_horizon, cfg.expert.action_dim],
            &d,
        );
        sample_actions(&m, &inp, noise, 10)
            .unwrap()
            .into_data()
            .try_to_vec::<f32>()
            .unwrap()
    };
    let a = run(p.ids.clone());
    assert_eq!(a.len(), cfg.action_horizon * cfg.expert.action_dim);
    let mut other = p.ids.clone();
    let last = other.len() - 1;
    assert!(!p.mask[last]);
    other[last] = 777; // a padded slot
    let diff = a
        .iter()
        .zip(run(other))
        .map(|(x, y)| (x - y).abs())
        .fold(0f32, f32::max);
    assert!(diff < 1e-6, "{diff}");
}
