//! A short, fixed-seed run of the request fuzzer (the long one is `bench/fuzz SECONDS`),
//! and every crashing input it has ever found, replayed: none may panic the server.

mod fuzz;

use fuzz::{crash_dir, Counts, Fuzzer};

#[test]
fn mutated_requests_never_panic_the_router() {
    let mut f = Fuzzer::new(20261217);
    let mut counts = Counts::default();
    let mut crashes = Vec::new();
    for _ in 0..3_000 {
        if let Err(c) = f.one(&mut counts) {
            crashes.push(c);
        }
    }
    for _ in 0..50_000 {
        if let Err(c) = f.decode_one(&mut counts) {
            crashes.push((String::new(), c));
        }
    }
    assert!(
        crashes.is_empty(),
        "{} crashes, first {:?}",
        crashes.len(),
        crashes.first()
    );
    // The mutations reach past the decoders: some requests are answered.
    assert!(counts.ok_replies > 50, "{counts:?}");
}

#[test]
fn saved_crashes_stay_fixed() {
    let Ok(dir) = std::fs::read_dir(crash_dir()) else {
        return; // no crash was ever found
    };
    let mut f = Fuzzer::new(0);
    let mut counts = Counts::default();
    for e in dir {
        let bytes = std::fs::read(e.unwrap().path()).unwrap();
        let cut = bytes
            .iter()
            .position(|&b| b == b'\n')
            .unwrap_or(bytes.len());
        let key = String::from_utf8_lossy(&bytes[..cut]).into_owned();
        let payload = bytes.get(cut + 1..).unwrap_or_default().to_vec();
        assert!(f.run(&key, &payload, &mut counts).is_ok(), "{key}");
    }
}
