//! MANO hand model (placeholder while formats compile).
