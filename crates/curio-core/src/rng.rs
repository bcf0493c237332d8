use rand::SeedableRng;

/// The generator every reproducible part of Curio uses. Callers own it and pass it down.
pub type CurioRng = rand_chacha::ChaCha8Rng;

/// A generator for `seed`, on an independent `stream` (so protocol sampling, rehearsal and
/// weight initialisation of one run never share draws).
pub fn seeded_rng(seed: u64, stream: u64) -> CurioRng {
    let mut rng = CurioRng::seed_from_u64(seed);
    rng.set_stream(stream);
    rng
}
