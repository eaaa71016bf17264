//! Tracker state as bytes: CBOR (RFC 8949) of the state's serde form.
//!
//! CBOR keeps every `f64` exactly, including the infinities and NaNs a log-weight or a gated
//! likelihood can hold, which JSON cannot; and it is self-describing, so a reader can tell a
//! state it does not know from a corrupt one. Encoding a state and decoding it again gives a
//! value equal bit for bit, so a tracker read back continues exactly as the one written.

use serde::de::DeserializeOwned;
use serde::Serialize;
use thiserror::Error;

#[derive(Debug, Error)]
pub enum StateError {
    #[error("tracker state does not encode: {0}")]
    Encode(String),
    #[error("tracker state does not decode: {0}")]
    Decode(String),
}

/// The CBOR bytes of `state`.
pub fn encode<T: Serialize>(state: &T) -> Result<Vec<u8>, StateError> {
    let mut bytes = Vec::new();
    ciborium::into_writer(state, &mut bytes).map_err(|e| StateError::Encode(e.to_string()))?;
    Ok(bytes)
}

/// The state written by [`encode`].
pub fn decode<T: DeserializeOwned>(bytes: &[u8]) -> Result<T, StateError> {
    ciborium::from_reader(bytes).map_err(|e| StateError::Decode(e.to_string()))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::rng::Rng;

    #[test]
    fn non_finite_floats_and_a_generator_mid_stream_round_trip_exactly() {
        let values = vec![f64::NEG_INFINITY, f64::INFINITY, -0.0, 1e-310, 0.1 + 0.2];
        let back: Vec<f64> = decode(&encode(&values).unwrap()).unwrap();
        assert_eq!(
            values.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
            back.iter().map(|v| v.to_bits()).collect::<Vec<_>>()
        );
        let nan: f64 = decode(&encode(&f64::NAN).unwrap()).unwrap();
        assert!(nan.is_nan());

        let mut rng = Rng::seed_from_u64(7);
        let _ = rng.normal();
        let mut copy: Rng = decode(&encode(&rng).unwrap()).unwrap();
        assert_eq!(rng, copy);
        for _ in 0..5 {
            assert_eq!(rng.normal().to_bits(), copy.normal().to_bits());
        }
    }

    #[test]
    fn bytes_that_are_not_a_state_are_an_error() {
        assert!(matches!(
            decode::<Vec<f64>>(b"\xff\x00garbage"),
            Err(StateError::Decode(_))
        ));
    }
}
