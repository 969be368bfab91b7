//! The state hash: blake3 of a canonical encoding, truncated to 128 bits.
//! Never `std`'s `DefaultHasher`, whose output may change between releases.

use magma_schemas::StateHash;

pub fn hash_bytes(bytes: &[u8]) -> StateHash {
    let h = blake3::hash(bytes);
    let mut out = [0u8; 16];
    out.copy_from_slice(&h.as_bytes()[..16]);
    StateHash(out)
}
