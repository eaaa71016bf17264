//! Messages on the wire: `Frame`, `TrackUpdate`, `UncertaintyMap` and session configuration,
//! as protobuf (from `proto/`) and JSON.
//!
//! Boundary: the only module that knows protobuf and JSON encodings; conversions to and from
//! core types live here and nowhere else. Empty until the service issue (#6).
