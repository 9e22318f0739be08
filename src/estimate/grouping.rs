//! Bogies and vehicles from the axle message's tags, the configured vehicle types, and the
//! axle spacing pattern.
//!
//! Consecutive axles closer than `bogie_max_gap_m` share a running gear (a bogie); an axle
//! with no such neighbour is a free axle (a two-axle wagon's wheelset). Vehicles then come
//! from three sources, in this order of trust:
//! - **tags**: a vehicle the message names starts at its `first_axle` and runs to the next
//!   tag, or over the axle count of its class when that is a configured vehicle type;
//! - **types**: a configured vehicle type (a class and its axle spacings) whose spacings
//!   match consecutive axles within `tolerance_m`;
//! - **pattern**: two or more running gears of one kind whose layout is symmetric: two or
//!   three free axles, or two or more bogies of the same wheelbase with equal gaps between
//!   them; two gears must be further apart than the axles either side of them (the gap
//!   inside a wagon is longer than those across its couplers). That covers two-axle
//!   wagons, bogie wagons, Bo-Bo-Bo and Co-Co locomotives and articulated units (Jacobs
//!   bogies), and it rejects a group of two coupled vehicles, whose gap across the coupler
//!   is not the gap between the bogies of one, and a pair that straddles a coupler.
//!
//! The untagged axles are split by dynamic programming into the fewest unrecognised gears,
//! then the least cost of vehicles (a known type costs 1, a pattern 2). A gear no vehicle explains keeps its bogie
//! and gets no vehicle, rather than a wrong one.

use serde::{Deserialize, Serialize};

use super::{AxleEstimate, VehicleEstimate};
use crate::pass::VehicleTag;

/// A known vehicle type: a class and its axle spacings (`[[estimator.vehicle_types]]`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VehicleType {
    pub class: String,
    /// Spacing of each pair of consecutive axles, front to back, m (n axles: n − 1).
    pub axle_spacings_m: Vec<f64>,
}

/// Where a vehicle's extent (and class) came from.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, schemars::JsonSchema,
)]
#[serde(rename_all = "kebab-case")]
pub enum VehicleSource {
    /// The axle message's vehicle tag.
    Tag,
    /// A configured vehicle type matched by its axle spacings.
    Type,
    /// The axle spacing pattern alone.
    #[default]
    Pattern,
}

/// How axles are grouped: the estimator's grouping keys.
#[derive(Debug, Clone, Copy)]
pub struct GroupingRules<'a> {
    /// Consecutive axles closer than this share a bogie, m.
    pub bogie_max_gap_m: f64,
    /// Tolerance on each spacing compared: a type's, or a pattern's symmetry, m.
    pub tolerance_m: f64,
    pub types: &'a [VehicleType],
}

/// One vehicle: its axles (0-based first, count) and what named it.
#[derive(Debug, Clone, PartialEq)]
pub struct VehicleGroup {
    pub first: usize,
    pub axles: usize,
    pub class: Option<String>,
    pub source: VehicleSource,
}

/// The grouping of a train's axles.
#[derive(Debug, Clone, PartialEq)]
pub struct Groups {
    /// 1-based bogie (running gear) of each axle.
    pub bogie_of: Vec<usize>,
    /// The vehicles found, in running order; axles outside them have no vehicle.
    pub vehicles: Vec<VehicleGroup>,
}

/// Groups axles at `distances` (m behind the first, running order), with the message's
/// vehicle `tags` if any.
pub fn group(distances: &[f64], tags: &[VehicleTag], rules: &GroupingRules) -> Groups {
    let n = distances.len();
    let mut vehicles = Vec::new();
    let mut start = 0;
    for (first, axles, class) in tagged(tags, n, rules) {
        vehicles.extend(by_pattern(distances, start, first, rules));
        vehicles.push(VehicleGroup {
            first,
            axles,
            class: Some(class),
            source: VehicleSource::Tag,
        });
        start = first + axles;
    }
    vehicles.extend(by_pattern(distances, start, n, rules));
    let bogie_of = bogies(distances, &vehicles, rules.bogie_max_gap_m);
    Groups { bogie_of, vehicles }
}

/// The tagged vehicles (0-based first axle, axle count, class), in order, each ending at
/// the next tag or after its type's axle count; tags that are out of order, out of range
/// or inside the vehicle before are left out.
fn tagged(tags: &[VehicleTag], n: usize, rules: &GroupingRules) -> Vec<(usize, usize, String)> {
    let mut firsts: Vec<&VehicleTag> = tags
        .iter()
        .filter(|t| (1..=n).contains(&t.first_axle))
        .collect();
    firsts.sort_by_key(|t| t.first_axle);
    firsts.dedup_by_key(|t| t.first_axle);
    let mut out: Vec<(usize, usize, String)> = Vec::new();
    for (k, t) in firsts.iter().enumerate() {
        let first = t.first_axle - 1;
        if out.last().is_some_and(|&(f, a, _)| first < f + a) {
            continue;
        }
        let next = firsts.get(k + 1).map_or(n, |u| u.first_axle - 1);
        let own = rules
            .types
            .iter()
            .find(|v| v.class == t.class)
            .map(|v| v.axle_spacings_m.len() + 1);
        let axles = own.map_or(next - first, |a| a.min(n - first));
        out.push((first, axles, t.class.clone()));
    }
    out
}

/// The running gears of axles `lo..hi`: (first axle, count).
fn gears(d: &[f64], lo: usize, hi: usize, bogie_max_gap_m: f64) -> Vec<(usize, usize)> {
    let mut out: Vec<(usize, usize)> = Vec::new();
    for i in lo..hi {
        match out.last_mut() {
            Some(g) if d[i] - d[i - 1] <= bogie_max_gap_m => g.1 += 1,
            _ => out.push((i, 1)),
        }
    }
    out
}

/// 1-based bogie of each axle: the gears, never across a vehicle's boundary.
fn bogies(d: &[f64], vehicles: &[VehicleGroup], bogie_max_gap_m: f64) -> Vec<usize> {
    let mut cuts: Vec<usize> = vec![0, d.len()];
    for v in vehicles {
        cuts.extend([v.first, v.first + v.axles]);
    }
    cuts.sort_unstable();
    cuts.dedup();
    let mut bogie_of = vec![0; d.len()];
    let mut count = 0;
    for w in cuts.windows(2) {
        for (first, axles) in gears(d, w[0], w[1], bogie_max_gap_m) {
            count += 1;
            bogie_of[first..first + axles].fill(count);
        }
    }
    bogie_of
}

/// The DP's cost of a gear that no vehicle explains, against one vehicle's.
const UNEXPLAINED: u32 = 1000;

/// The vehicles of axles `lo..hi` by type and pattern: the split into whole gears with
/// the fewest unexplained gears, then the least cost of vehicles (a type 1, a pattern 2); of
/// two splits that tie, the one that explains the front.
fn by_pattern(d: &[f64], lo: usize, hi: usize, rules: &GroupingRules) -> Vec<VehicleGroup> {
    let gs = gears(d, lo, hi, rules.bogie_max_gap_m);
    let m = gs.len();
    // best[g]: (cost, choice) of gears g.. ; choice = (gears taken, vehicle if any).
    let mut best: Vec<(u32, usize, Option<VehicleGroup>)> = vec![(0, 0, None); m + 1];
    let longest_type = rules
        .types
        .iter()
        .map(|t| t.axle_spacings_m.len() + 1)
        .max();
    for g in (0..m).rev() {
        best[g] = (UNEXPLAINED + best[g + 1].0, 1, None);
        for end in g + 2..=m {
            let first = gs[g].0;
            let axles = gs[end - 1].0 + gs[end - 1].1 - first;
            // Gears that are not alike stay so with more gears: past the longest type,
            // no longer span can be a vehicle (the DP is then linear in the gears).
            let alike = alike(d, &gs[g..end], rules.tolerance_m);
            if !alike && longest_type.is_none_or(|l| axles > l) {
                break;
            }
            let found = of_type(d, first, axles, rules)
                .map(|class| (1, Some(class), VehicleSource::Type))
                .or_else(|| {
                    (alike && symmetric(d, &gs[g..end], rules.tolerance_m)).then_some((
                        2,
                        None,
                        VehicleSource::Pattern,
                    ))
                });
            let Some((cost, class, source)) = found else {
                continue;
            };
            let total = cost + best[end].0;
            // On a tie with leaving gear g unexplained, the vehicle at the front.
            if total < best[g].0 || (total == best[g].0 && best[g].2.is_none()) {
                let v = VehicleGroup {
                    first,
                    axles,
                    class,
                    source,
                };
                best[g] = (total, end - g, Some(v));
            }
        }
        // A single gear matching a type (a vehicle of one bogie is not a pattern).
        if let Some(class) = of_type(d, gs[g].0, gs[g].1, rules) {
            let total = 1 + best[g + 1].0;
            if total < best[g].0 {
                let v = VehicleGroup {
                    first: gs[g].0,
                    axles: gs[g].1,
                    class: Some(class),
                    source: VehicleSource::Type,
                };
                best[g] = (total, 1, Some(v));
            }
        }
    }
    let mut out = Vec::new();
    let mut g = 0;
    while g < m {
        let (_, taken, v) = &best[g];
        out.extend(v.clone());
        g += taken;
    }
    out
}

/// The class of the first configured type whose spacings match axles `first..first+axles`.
fn of_type(d: &[f64], first: usize, axles: usize, rules: &GroupingRules) -> Option<String> {
    let spacings = &d[first..first + axles];
    rules
        .types
        .iter()
        .find(|t| {
            t.axle_spacings_m.len() + 1 == axles
                && t.axle_spacings_m
                    .iter()
                    .zip(spacings.windows(2))
                    .all(|(s, w)| (w[1] - w[0] - s).abs() <= rules.tolerance_m)
        })
        .map(|t| t.class.clone())
}

/// The gap from gear `j` of `gs` to gear `j + 1`, m.
fn gear_gap(d: &[f64], gs: &[(usize, usize)], j: usize) -> f64 {
    d[gs[j + 1].0] - d[gs[j].0 + gs[j].1 - 1]
}

/// Whether gears `gs` (consecutive) are alike: of one axle count and the first one's
/// spacings, at most three if free axles, with equal gaps between them. Gears that are
/// not alike stay so however many gears follow.
fn alike(d: &[f64], gs: &[(usize, usize)], tol: f64) -> bool {
    let (first, k) = gs[0];
    if gs.iter().any(|g| g.1 != k) || (k == 1 && gs.len() > 3) {
        return false;
    }
    let near = |a: f64, b: f64| (a - b).abs() <= tol;
    let same_spacings = |g: &(usize, usize)| {
        (0..k - 1).all(|i| near(d[g.0 + i + 1] - d[g.0 + i], d[first + i + 1] - d[first + i]))
    };
    gs.iter().all(same_spacings)
        && (1..gs.len().saturating_sub(1)).all(|j| near(gear_gap(d, gs, j), gear_gap(d, gs, 0)))
}

/// Whether gears `gs` (two or more, consecutive, [`alike`]) make one symmetric vehicle:
/// two or three free axles equally spaced, or bogies of one axle count and wheelbase with
/// equal gaps between them; a vehicle of two gears has them further apart than the axles
/// either side of it are from them.
fn symmetric(d: &[f64], gs: &[(usize, usize)], tol: f64) -> bool {
    let (first, k) = gs[0];
    if gs.len() < 2 {
        return false;
    }
    // Two gears: the gap between them is the vehicle's own, longer than those across its
    // couplers (else the pair may straddle a coupler).
    let last = gs[gs.len() - 1].0 + gs[gs.len() - 1].1 - 1;
    let outside = [
        first.checked_sub(1).map(|i| d[first] - d[i]),
        d.get(last + 1).map(|x| x - d[last]),
    ];
    if gs.len() == 2 && outside.iter().flatten().any(|&g| g >= gear_gap(d, gs, 0)) {
        return false;
    }
    // The bogie's own spacings read the same from either end.
    let spacing = |i: usize| d[first + i + 1] - d[first + i];
    (0..k.saturating_sub(1)).all(|i| (spacing(i) - spacing(k - 2 - i)).abs() <= tol)
}

impl Groups {
    /// 1-based vehicle of each axle, where one was found.
    pub fn vehicle_of(&self) -> Vec<Option<usize>> {
        let mut of = vec![None; self.bogie_of.len()];
        for (k, v) in self.vehicles.iter().enumerate() {
            of[v.first..v.first + v.axles].fill(Some(k + 1));
        }
        of
    }

    /// Sums per vehicle.
    pub fn vehicle_sums(&self, axles: &[AxleEstimate]) -> Vec<VehicleEstimate> {
        self.vehicles
            .iter()
            .enumerate()
            .map(|(k, v)| {
                let members = &axles[v.first..v.first + v.axles];
                let load_kn: f64 = members.iter().map(|a| a.axle_load_kn).sum();
                let mut bogie_loads_kn: Vec<f64> = Vec::new();
                let mut last = None;
                for a in members {
                    let b = self.bogie_of[a.axle - 1];
                    if last != Some(b) {
                        bogie_loads_kn.push(0.0);
                        last = Some(b);
                    }
                    *bogie_loads_kn.last_mut().expect("pushed") += a.axle_load_kn;
                }
                VehicleEstimate {
                    vehicle: k + 1,
                    first_axle: v.first + 1,
                    axles: v.axles,
                    class: v.class.clone(),
                    source: v.source,
                    load_kn,
                    mass_t: load_kn / crate::model::vehicle::GRAVITY,
                    left_kn: members.iter().map(|a| a.left_n).sum::<f64>() / 1000.0,
                    right_kn: members.iter().map(|a| a.right_n).sum::<f64>() / 1000.0,
                    bogie_loads_kn,
                }
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const PLAIN: GroupingRules = GroupingRules {
        bogie_max_gap_m: 2.7,
        tolerance_m: 0.05,
        types: &[],
    };

    /// (first axle 1-based, axles, source) of each vehicle.
    fn shape(g: &Groups) -> Vec<(usize, usize, VehicleSource)> {
        g.vehicles
            .iter()
            .map(|v| (v.first + 1, v.axles, v.source))
            .collect()
    }

    /// The benchmark train: a Bo-Bo-Bo locomotive, a two-axle and a bogie wagon.
    const BENCHMARK: [f64; 12] = [
        0.0, 2.15, 5.25, 7.4, 10.5, 12.65, 18.35, 27.35, 32.55, 34.35, 48.35, 50.15,
    ];

    #[test]
    fn bogie_wagons_are_paired_into_vehicles() {
        // Three 4-axle wagons: wheelbase 1.8 m, bogie centres 10 m, 3.2 m across couplers.
        let wagon = [0.0, 1.8, 10.0, 11.8];
        let d: Vec<f64> = (0..12)
            .map(|k| (k / 4) as f64 * 15.0 + wagon[k % 4])
            .collect();
        let g = group(&d, &[], &PLAIN);
        assert_eq!(g.bogie_of, vec![1, 1, 2, 2, 3, 3, 4, 4, 5, 5, 6, 6]);
        let p = VehicleSource::Pattern;
        assert_eq!(shape(&g), vec![(1, 4, p), (5, 4, p), (9, 4, p)]);
    }

    #[test]
    fn two_axle_wagons_pair_their_free_axles() {
        let g = group(&[0.0, 9.0, 13.0, 22.0], &[], &PLAIN);
        assert_eq!(g.bogie_of, vec![1, 2, 3, 4]);
        assert_eq!(g.vehicle_of(), vec![Some(1), Some(1), Some(2), Some(2)]);
    }

    #[test]
    fn the_benchmark_train_is_a_locomotive_a_two_axle_and_a_bogie_wagon() {
        let g = group(&BENCHMARK, &[], &PLAIN);
        assert_eq!(g.bogie_of, vec![1, 1, 2, 2, 3, 3, 4, 5, 6, 6, 7, 7]);
        let p = VehicleSource::Pattern;
        assert_eq!(shape(&g), vec![(1, 6, p), (7, 2, p), (9, 4, p)]);
    }

    #[test]
    fn an_articulated_unit_is_one_vehicle_and_two_coupled_wagons_are_two() {
        // Three bogies, two bodies on a shared Jacobs bogie, 14.2 m between bogie
        // centres; then two bogie wagons whose coupler gap (4.6 m) is not their 14 m.
        let unit = [0.0, 1.8, 16.0, 17.8, 32.0, 33.8];
        let wagon = [0.0, 1.8, 15.8, 17.6];
        let mut d = unit.to_vec();
        for w in 0..2 {
            let base = 33.8 + 4.6 + w as f64 * (17.6 + 4.6);
            d.extend(wagon.iter().map(|x| base + x));
        }
        let g = group(&d, &[], &PLAIN);
        let p = VehicleSource::Pattern;
        assert_eq!(shape(&g), vec![(1, 6, p), (7, 4, p), (11, 4, p)]);
    }

    #[test]
    fn a_pattern_nothing_explains_keeps_its_bogies_and_gets_no_vehicle() {
        // A bogie wagon, then a lone bogie (a wagon with one bogie missing in the list).
        let d = [0.0, 1.8, 15.8, 17.6, 22.2, 24.0];
        let g = group(&d, &[], &PLAIN);
        assert_eq!(g.bogie_of, vec![1, 1, 2, 2, 3, 3]);
        assert_eq!(shape(&g), vec![(1, 4, VehicleSource::Pattern)]);
        assert_eq!(g.vehicle_of()[4..], [None, None]);
    }

    /// The benchmark's locomotive as a configured type.
    fn bo_bo_bo() -> [VehicleType; 1] {
        [VehicleType {
            class: "Bo-Bo-Bo".into(),
            axle_spacings_m: vec![2.15, 3.1, 2.15, 3.1, 2.15],
        }]
    }

    #[test]
    fn a_pair_across_a_coupler_is_no_vehicle() {
        // A lone bogie at the front, then a bogie wagon (14 m inside, 4.6 m across).
        let g = group(&[0.0, 1.8, 6.4, 8.2, 22.2, 24.0], &[], &PLAIN);
        assert_eq!(shape(&g), vec![(3, 4, VehicleSource::Pattern)]);
        // Two-axle wagons (9 m wheelbase, 4 m across couplers), the first axle missing.
        let g = group(&[0.0, 4.0, 13.0, 17.0, 26.0], &[], &PLAIN);
        let p = VehicleSource::Pattern;
        assert_eq!(shape(&g), vec![(2, 2, p), (4, 2, p)]);
        assert_eq!(g.vehicle_of()[0], None);
    }

    #[test]
    fn a_configured_type_names_its_vehicles() {
        let types = bo_bo_bo();
        let rules = GroupingRules {
            types: &types,
            ..PLAIN
        };
        let g = group(&BENCHMARK, &[], &rules);
        assert_eq!(g.vehicles[0].class.as_deref(), Some("Bo-Bo-Bo"));
        assert_eq!(g.vehicles[0].source, VehicleSource::Type);
        assert_eq!(
            (g.vehicles[1].class.clone(), g.vehicles[2].axles),
            (None, 4)
        );
        // A first wheelbase off by more than the tolerance: not the class, nor a pattern
        // (its bogies differ); the locomotive's axles get no vehicle rather than a wrong one.
        let mut d = BENCHMARK;
        d[1] += 0.08;
        let g = group(&d, &[], &rules);
        let p = VehicleSource::Pattern;
        assert_eq!(shape(&g), vec![(7, 2, p), (9, 4, p)]);
    }

    #[test]
    fn tags_override_the_pattern() {
        let tag = |first_axle: usize, class: &str| VehicleTag {
            first_axle,
            class: class.into(),
        };
        // The message says the first four axles are one vehicle and the next two another.
        let tags = [tag(1, "A"), tag(5, "B"), tag(7, "C")];
        let g = group(&BENCHMARK, &tags, &PLAIN);
        let t = VehicleSource::Tag;
        assert_eq!(shape(&g), vec![(1, 4, t), (5, 2, t), (7, 6, t)]);
        assert_eq!(g.vehicles[1].class.as_deref(), Some("B"));
        // A bogie does not cross a tagged vehicle's end.
        assert_eq!(g.bogie_of[6..8], [4, 5]);
        // One tag of a configured type spans its own axles; the rest follow the pattern.
        let types = bo_bo_bo();
        let rules = GroupingRules {
            types: &types,
            ..PLAIN
        };
        let g = group(&BENCHMARK, &[tag(1, "Bo-Bo-Bo")], &rules);
        let p = VehicleSource::Pattern;
        assert_eq!(shape(&g), vec![(1, 6, t), (7, 2, p), (9, 4, p)]);
    }
}
