//! Seed derivation: every random stream comes from the run seed and a stable index, so results
//! never depend on `--jobs` or scheduling order.

/// SplitMix64's finalizer: a bijective mix with good avalanche.
pub fn splitmix64(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// The seed of episode `index` of a run seeded with `run_seed`.
pub fn episode_seed(run_seed: u64, index: u64) -> u64 {
    splitmix64(splitmix64(run_seed) ^ index)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn episode_seeds_differ_and_are_stable() {
        assert_ne!(episode_seed(1, 0), episode_seed(1, 1));
        assert_ne!(episode_seed(1, 0), episode_seed(2, 0));
        assert_eq!(episode_seed(7, 3), episode_seed(7, 3));
    }

    /// SplitMix64's published outputs from state 0 (Vigna's splitmix64.c: 0xe220a8397b1dcdaf,
    /// then 0x6e789e6aa1b965f4), and the derivation every scenario and episode seed goes
    /// through, pinned: changing either changes every dataset and evaluation.
    #[test]
    fn the_seed_derivation_is_pinned() {
        assert_eq!(splitmix64(0), 0xE220_A839_7B1D_CDAF);
        assert_eq!(splitmix64(0x9E37_79B9_7F4A_7C15), 0x6E78_9E6A_A1B9_65F4);
        assert_eq!(episode_seed(1, 0), splitmix64(splitmix64(1)));
        assert_eq!(episode_seed(1, 0), GOLDEN_EPISODE_SEED_1_0);
    }

    const GOLDEN_EPISODE_SEED_1_0: u64 = 0x5E41_AB08_7439_611E;
}
