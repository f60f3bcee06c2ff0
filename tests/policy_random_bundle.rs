//! `write_random_bundle`: a bundle shaped like a trained one, with streamed random bf16 weights,
//! loads through the verified `Bundle::load` (memory-mapped, weights kept bf16) and refuses a
//! corrupted weights file.

use burn::tensor::{DType, Device};
use unimem::model::checkpoint::StoreDtype;
use unimem::policy::bundle::{write_random_bundle, Bundle, WEIGHTS};

mod runtime_support;

#[test]
fn a_random_bundle_like_a_trained_one_loads_in_bf16() {
    let like = runtime_support::bundle();
    let d = Device::flex();
    let trained = Bundle::load(like, &d).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("random");
    let cfg = trained.model.pi05.clone();
    let n = write_random_bundle(like, &cfg, 3, StoreDtype::BF16, &out, false).unwrap();
    assert_eq!(n, std::fs::metadata(out.join(WEIGHTS)).unwrap().len());
    let b = Bundle::load(&out, &d).unwrap();
    assert_eq!(b.policy, trained.policy, "policy settings are copied");
    assert_eq!(b.model, trained.model, "same size: the same model file");
    assert_eq!(b.manifest.step, 0);
    assert_eq!(b.net.pi05.gemma.embed.val().dtype(), DType::BF16);
    assert_eq!(
        b.net.pi05.gemma.layers[0].block.q.weight.val().dtype(),
        DType::BF16
    );
    assert_eq!(b.net.pi05.compute_dtype(), DType::F32);
    // an existing folder is kept unless asked
    let e = write_random_bundle(like, &cfg, 3, StoreDtype::BF16, &out, false)
        .err()
        .unwrap();
    assert!(format!("{e:#}").contains("random"), "{e:#}");
    // a flipped byte in the weights is refused by the hash check
    let p = out.join(WEIGHTS);
    let mut bytes = std::fs::read(&p).unwrap();
    let last = bytes.len() - 1;
    bytes[last] ^= 1;
    std::fs::write(&p, &bytes).unwrap();
    let e = Bundle::load(&out, &d).err().unwrap();
    assert!(format!("{e:#}").contains("SHA-256"), "{e:#}");
}
