//! Silent-frame clipping (paper §6.2; METHOD.md §2). Per frame and hand, `min_dist` is
//! the distance from the hand's vertices to the nearest object vertex; a frame is in
//! contact when either hand's `min_dist` is below the threshold. The clip keeps
//! `[first − margin, last + margin]` of the in-contact frames, clamped to the sequence;
//! a sequence with no contact frame has no clip.

use super::object::ObjectModel;
use crate::posing::Rigid;

/// Minimum hand-to-object vertex distance (m) of one hand (vertices in the object frame).
pub fn min_distance(object: &ObjectModel, parts: &[Rigid], hand_vertices: &[[f64; 3]]) -> f64 {
    object.min_distance2(parts, hand_vertices).sqrt()
}

/// The kept frame range `start..end`, or `None` when no frame is in contact.
/// `min_distances[l]` holds each hand's minimum distance at frame l.
pub fn clip_range(min_distances: &[[f64; 2]], threshold: f64, margin: usize) -> Option<std::ops::Range<usize>> {
    let in_contact = |d: &[f64; 2]| d[0] < threshold || d[1] < threshold;
    let first = min_distances.iter().position(in_contact)?;
    let last = min_distances.iter().rposition(in_contact)?;
    Some(first.saturating_sub(margin)..(last + margin + 1).min(min_distances.len()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn clips_to_contact_with_margin() {
        let far = [1.0, 1.0];
        let mut d = vec![far; 20];
        d[6] = [0.004, 1.0]; // left hand touches
        d[9] = [1.0, 0.001]; // right hand touches
        d[13] = [0.0049, 0.2];
        assert_eq!(clip_range(&d, 0.005, 0), Some(6..14));
        assert_eq!(clip_range(&d, 0.005, 2), Some(4..16));
        assert_eq!(clip_range(&d, 0.005, 10), Some(0..20));
        assert_eq!(clip_range(&d, 0.001, 0), None, "strictly below the threshold");
        assert_eq!(clip_range(&[far; 5], 0.005, 3), None);
        d[0] = [0.0, 0.0];
        assert_eq!(clip_range(&d, 0.005, 1), Some(0..15));
    }
}
