//! numpy's default generator, bit for bit: `np.random.Generator(np.random.PCG64(
//! np.random.SeedSequence(seed)))`, which is what gymnasium's `np_random(seed)` makes. An env
//! whose dynamics read its noise (FrankaKitchen's position targets are built from the noisy
//! observation) equals the reference only when it draws the very same numbers.
//!
//! Three pieces, each as numpy 2.x writes it (`numpy/random/bit_generator.pyx`,
//! `src/pcg64/pcg64.h`, `src/distributions/distributions.c`):
//! - `SeedSequence`: the seed's 32-bit words hashed into a pool of four, then
//!   `generate_state(4, uint64)`;
//! - PCG64 (XSL RR 128/64): `state = state * MULT + inc`, output `rotr(hi ^ lo, hi >> 58)`,
//!   seeded with `initstate = s0 << 64 | s1`, `initseq = s2 << 64 | s3`;
//! - `random()` = `(next_u64 >> 11) * 2^-53`, `uniform(lo, hi)` = `lo + (hi - lo) * random()`.

const INIT_A: u32 = 0x43b0_d7e5;
const MULT_A: u32 = 0x931e_8875;
const INIT_B: u32 = 0x8b51_f9dd;
const MULT_B: u32 = 0x58f3_8ded;
const MIX_MULT_L: u32 = 0xca01_f9dd;
const MIX_MULT_R: u32 = 0x4973_f715;
const XSHIFT: u32 = 16;
const POOL: usize = 4;
const PCG_MULT: u128 = 0x2360_ed05_1fc6_5da4_4385_df64_9fcc_f645;

fn hashmix(value: u32, hash_const: &mut u32) -> u32 {
    let mut v = value ^ *hash_const;
    *hash_const = hash_const.wrapping_mul(MULT_A);
    v = v.wrapping_mul(*hash_const);
    v ^ (v >> XSHIFT)
}

fn mix(x: u32, y: u32) -> u32 {
    let r = MIX_MULT_L
        .wrapping_mul(x)
        .wrapping_sub(MIX_MULT_R.wrapping_mul(y));
    r ^ (r >> XSHIFT)
}

/// `SeedSequence(seed).generate_state(4, np.uint64)`.
fn seed_sequence_state(seed: u128) -> [u64; 4] {
    // The seed as numpy coerces an int: its 32-bit words, least significant first (0 is [0]).
    let mut entropy = Vec::new();
    let mut x = seed;
    loop {
        entropy.push(x as u32);
        x >>= 32;
        if x == 0 {
            break;
        }
    }
    let mut pool = [0u32; POOL];
    let mut h = INIT_A;
    for (i, p) in pool.iter_mut().enumerate() {
        *p = hashmix(entropy.get(i).copied().unwrap_or(0), &mut h);
    }
    for src in 0..POOL {
        for dst in 0..POOL {
            if src != dst {
                let hashed = hashmix(pool[src], &mut h);
                pool[dst] = mix(pool[dst], hashed);
            }
        }
    }
    for &word in entropy.iter().skip(POOL) {
        for p in pool.iter_mut() {
            let hashed = hashmix(word, &mut h);
            *p = mix(*p, hashed);
        }
    }
    let mut words = [0u32; 8];
    let mut h = INIT_B;
    for (i, w) in words.iter_mut().enumerate() {
        let mut v = pool[i % POOL] ^ h;
        h = h.wrapping_mul(MULT_B);
        v = v.wrapping_mul(h);
        *w = v ^ (v >> XSHIFT);
    }
    std::array::from_fn(|i| words[2 * i] as u64 | (words[2 * i + 1] as u64) << 32)
}

/// numpy's `Generator(PCG64(SeedSequence(seed)))`, for the draws pdt's envs make.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct NumpyRng {
    state: u128,
    inc: u128,
}

impl NumpyRng {
    pub fn new(seed: u128) -> NumpyRng {
        let s = seed_sequence_state(seed);
        let initstate = (s[0] as u128) << 64 | s[1] as u128;
        let initseq = (s[2] as u128) << 64 | s[3] as u128;
        let mut rng = NumpyRng {
            state: 0,
            inc: initseq << 1 | 1,
        };
        rng.step();
        rng.state = rng.state.wrapping_add(initstate);
        rng.step();
        rng
    }

    fn step(&mut self) {
        self.state = self.state.wrapping_mul(PCG_MULT).wrapping_add(self.inc);
    }

    pub fn next_u64(&mut self) -> u64 {
        self.step();
        let (hi, lo) = ((self.state >> 64) as u64, self.state as u64);
        (hi ^ lo).rotate_right((hi >> 58) as u32)
    }

    /// `Generator.random()`: a double in [0, 1) from the top 53 bits.
    pub fn random(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 * (1.0 / 9_007_199_254_740_992.0)
    }

    /// `Generator.uniform(low, high)`.
    pub fn uniform(&mut self, low: f64, high: f64) -> f64 {
        low + (high - low) * self.random()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Read from numpy 2.x: `SeedSequence(seed).generate_state(4, np.uint64)`, then
    /// `Generator(PCG64(SeedSequence(seed)))`'s `uniform(-1, 1, size=3)` and `random()`.
    #[test]
    fn draws_equal_numpys() {
        let cases: [(u128, [u64; 4], [f64; 4]); 4] = [
            (
                0,
                [
                    0xdb2cd7e7b0f478be,
                    0xabf4641a2c71ba49,
                    0x20c6ed6d9d7b8d41,
                    0x2c4099de223c39d4,
                ],
                [
                    0.2739233746429086,
                    -0.4604265724722594,
                    -0.9180529521276106,
                    0.016527635528529094,
                ],
            ),
            (
                42,
                [
                    0x9f1e2e6dcd540ab7,
                    0xd57873dc79fb94b6,
                    0x7d282a1b64d420b7,
                    0x336579714692d5ff,
                ],
                [
                    0.5479120971119267,
                    -0.12224312049589536,
                    0.7171958398227649,
                    0.6973680290593639,
                ],
            ),
            (
                (1 << 32) + 5,
                [
                    0xf9c15bd6e249d9ac,
                    0xb2021b4036320ed7,
                    0x9388b47fe6dcf739,
                    0x5eeba8d9ad6439e1,
                ],
                [
                    0.5484083607477623,
                    -0.058554633623813857,
                    0.39176068868422975,
                    0.8165376458429717,
                ],
            ),
            (
                123456789012345678901234567890,
                [
                    0xa3746ed88d04db73,
                    0x9d436f2d32f0df5f,
                    0x3ceec5120fb8166f,
                    0x990b1915c7115e7e,
                ],
                [
                    -0.3091241916745351,
                    -0.32843327666864686,
                    -0.6980101908132825,
                    0.9170506721453346,
                ],
            ),
        ];
        for (seed, state, draws) in cases {
            assert_eq!(seed_sequence_state(seed), state, "seed {seed}");
            let mut rng = NumpyRng::new(seed);
            let got = [
                rng.uniform(-1.0, 1.0),
                rng.uniform(-1.0, 1.0),
                rng.uniform(-1.0, 1.0),
                rng.random(),
            ];
            assert_eq!(got, draws, "seed {seed}");
        }
    }
}
