//! The prep stages, each a plain function over one sequence (or frame) that can be
//! tested alone: object parts and queries ([`object`]), silent-frame clipping
//! ([`clip`]), the object-centric frame ([`canon`]), BPS features ([`bps`]) and
//! contact/correspondence labels ([`labels`]).

pub mod bps;
pub mod canon;
pub mod clip;
pub mod labels;
pub mod object;
