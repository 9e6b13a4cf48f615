//! Ranked drop zones (docs/method.md, step 7): the heuristic ranking, and the
//! merge of a VLM's choice with it.

use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use super::candidates::{centre_distance, Candidate};
use super::ground_candidates::GroundFigures;

/// Who put a zone at its rank.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "lowercase")]
pub enum ZoneSource {
    Vlm,
    Heuristic,
}

/// A drop zone as returned to the caller.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct RankedZone {
    /// 1 = best.
    pub rank: usize,
    /// The candidate's lattice index.
    pub index: usize,
    pub cx: f64,
    pub cy: f64,
    pub r: f64,
    pub safe_ratio: f64,
    /// Why it is at this rank, 1-2 sentences.
    pub reason: String,
    pub source: ZoneSource,
    /// Where the zone lies on the ground (with a camera).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ground: Option<GroundFigures>,
}

/// The heuristic's reason for a candidate, e.g. "safe ratio 0.99, 120 px
/// from the frame centre". The ratio is rounded down, so 1.00 means wholly safe.
pub fn heuristic_reason(candidate: &Candidate, width: usize, height: usize) -> String {
    let ratio = (candidate.safe_ratio * 100.0).floor() / 100.0;
    match &candidate.ground {
        Some(g) => {
            let clear = g.clearance_m.map_or_else(
                || "no hazard in view".to_string(),
                |c| format!("{c:.1} m from the nearest hazard"),
            );
            format!(
                "safe ratio {ratio:.2}, {clear}, {:.1} m from below the drone",
                g.distance_m
            )
        }
        None => format!(
            "safe ratio {ratio:.2}, {:.0} px from the frame centre",
            centre_distance(candidate, width, height)
        ),
    }
}

fn zone(rank: usize, candidate: &Candidate, reason: String, source: ZoneSource) -> RankedZone {
    RankedZone {
        rank,
        index: candidate.index,
        cx: candidate.cx,
        cy: candidate.cy,
        r: candidate.r,
        safe_ratio: candidate.safe_ratio,
        reason,
        source,
        ground: candidate.ground.clone(),
    }
}

/// The first `top_n` feasible candidates, each with a short reason.
pub fn heuristic_zones(ordered: &[Candidate], top_n: usize, width: usize, height: usize) -> Vec<RankedZone> {
    merge_ranking(&[], ordered, top_n, width, height)
}

/// A VLM's ranking (`(index, reason)`, best first) checked against the feasible
/// candidates: unknown or repeated indices are dropped, and missing places are
/// filled from the heuristic order (`source: heuristic`).
///
/// A VLM entry with a blank reason gets the heuristic's reason.
pub fn merge_ranking(
    chosen: &[(usize, String)],
    ordered: &[Candidate],
    top_n: usize,
    width: usize,
    height: usize,
) -> Vec<RankedZone> {
    let mut zones: Vec<RankedZone> = Vec::with_capacity(top_n.min(ordered.len()));
    let taken = |zones: &[RankedZone], index: usize| zones.iter().any(|z| z.index == index);
    for (index, reason) in chosen {
        if zones.len() >= top_n {
            break;
        }
        let Some(candidate) = ordered.iter().find(|c| c.index == *index) else {
            continue;
        };
        if taken(&zones, *index) {
            continue;
        }
        let reason = match reason.trim() {
            "" => heuristic_reason(candidate, width, height),
            text => text.to_string(),
        };
        zones.push(zone(zones.len() + 1, candidate, reason, ZoneSource::Vlm));
    }
    for candidate in ordered {
        if zones.len() >= top_n {
            break;
        }
        if !taken(&zones, candidate.index) {
            let reason = heuristic_reason(candidate, width, height);
            zones.push(zone(zones.len() + 1, candidate, reason, ZoneSource::Heuristic));
        }
    }
    zones
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn candidate(index: usize, safe_ratio: f64) -> Candidate {
        Candidate {
            index,
            cx: 100.0 + 200.0 * index as f64,
            cy: 100.0,
            r: 100.0,
            safe_ratio,
            area_px: 31417,
            ground: None,
        }
    }

    fn ordered() -> Vec<Candidate> {
        vec![
            candidate(4, 1.0),
            candidate(2, 0.99),
            candidate(7, 0.97),
            candidate(0, 0.96),
        ]
    }

    #[test]
    fn heuristic_zones_are_the_first_top_n_with_ranks_and_reasons() {
        let zones = heuristic_zones(&ordered(), 3, 1280, 720);
        assert_eq!(zones.iter().map(|z| z.index).collect::<Vec<_>>(), vec![4, 2, 7]);
        assert_eq!(zones.iter().map(|z| z.rank).collect::<Vec<_>>(), vec![1, 2, 3]);
        assert!(zones.iter().all(|z| z.source == ZoneSource::Heuristic));
        // Candidate 2 is at (500, 100); the centre is (639.5, 359.5): 294.8 px.
        assert_eq!(zones[1].reason, "safe ratio 0.99, 295 px from the frame centre");
    }

    #[test]
    fn reason_rounds_the_safe_ratio_down() {
        assert!(heuristic_reason(&candidate(0, 0.9999), 1280, 720).starts_with("safe ratio 0.99,"));
    }

    #[test]
    fn fewer_feasible_candidates_than_top_n_gives_fewer_zones() {
        assert_eq!(heuristic_zones(&ordered()[..2], 3, 1280, 720).len(), 2);
        assert!(heuristic_zones(&[], 3, 1280, 720).is_empty());
    }

    #[test]
    fn vlm_order_and_reasons_are_kept_and_the_rest_is_filled_heuristically() {
        let chosen = vec![(7, "near the door".to_string())];
        let zones = merge_ranking(&chosen, &ordered(), 3, 1280, 720);
        assert_eq!(zones.iter().map(|z| z.index).collect::<Vec<_>>(), vec![7, 4, 2]);
        assert_eq!(zones[0].reason, "near the door");
        assert_eq!(zones[0].source, ZoneSource::Vlm);
        assert_eq!(zones[1].source, ZoneSource::Heuristic);
        assert_eq!(zones.iter().map(|z| z.rank).collect::<Vec<_>>(), vec![1, 2, 3]);
    }

    #[test]
    fn unknown_repeated_and_infeasible_indices_are_dropped() {
        let chosen = vec![
            (99, "unknown".to_string()),
            (2, "first".to_string()),
            (2, "again".to_string()),
            (5, "not feasible".to_string()),
            (0, "last".to_string()),
        ];
        let zones = merge_ranking(&chosen, &ordered(), 3, 1280, 720);
        assert_eq!(zones.iter().map(|z| z.index).collect::<Vec<_>>(), vec![2, 0, 4]);
        assert_eq!(zones[1].reason, "last");
        assert_eq!(zones[2].source, ZoneSource::Heuristic);
    }

    #[test]
    fn a_blank_vlm_reason_is_replaced_by_the_heuristic_one() {
        let zones = merge_ranking(&[(4, "  ".to_string())], &ordered(), 1, 1280, 720);
        assert_eq!(zones[0].source, ZoneSource::Vlm);
        assert!(zones[0].reason.starts_with("safe ratio 1.00"));
    }

    proptest! {
        #[test]
        fn merged_rankings_hold_only_feasible_distinct_indices(
            chosen in proptest::collection::vec(0usize..12, 0..8),
            feasible in proptest::collection::btree_set(0usize..12, 0..8),
            top_n in 1usize..6,
        ) {
            let ordered: Vec<Candidate> = feasible.iter().map(|&i| candidate(i, 0.99)).collect();
            let chosen: Vec<(usize, String)> = chosen.into_iter().map(|i| (i, "x".to_string())).collect();
            let zones = merge_ranking(&chosen, &ordered, top_n, 1280, 720);
            prop_assert_eq!(zones.len(), top_n.min(ordered.len()));
            for (k, z) in zones.iter().enumerate() {
                prop_assert_eq!(z.rank, k + 1);
                prop_assert!(feasible.contains(&z.index));
                prop_assert!(zones[..k].iter().all(|o| o.index != z.index));
            }
        }
    }
}
