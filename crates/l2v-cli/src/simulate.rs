//! `l2v simulate`: a 2D laser in generated floor plans, for demos without real data.
//!
//! A floor plan is a grid of junctions joined by 2 m wide corridors (a random spanning
//! tree plus a few extra links, so there are loops, corners, T-junctions, crossings and
//! dead ends), one junction widened into a lobby, and rooms off the corridors behind 1 m
//! doors. The robot walks the corridor graph at random, now and then stepping into a room
//! and out again, so places are revisited: the ground truth "same place" retrieval needs.
//! Each scan is ray cast against the wall segments (181 beams over 180°, 1 cm noise, no
//! return past 30 m written as 81.83 like a SICK LMS log) and written as a CARMEN `FLASER`
//! line with its true pose; `FILE.places.csv` names the place of every scan.

use std::f64::consts::{FRAC_PI_2, PI};
use std::io::Write;
use std::path::{Path, PathBuf};

const CORRIDOR_HALF: f64 = 1.0;
const LOBBY_HALF: f64 = 4.5;
const ROOM_DEPTH: f64 = 4.0;
const DOOR: f64 = 1.0;
const BEAMS: usize = 181;
const MAX_RANGE: f64 = 30.0;
const NO_RETURN: f64 = 81.83;
const STEP_M: f64 = 0.35;
const TURN_RAD: f64 = 0.5;

/// SplitMix64: a few lines of well-known PRNG, so a seed gives the same log everywhere.
pub struct Rng(u64);

impl Rng {
    pub fn new(seed: u64) -> Self {
        Rng(seed ^ 0x9E37_79B9_7F4A_7C15)
    }
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    fn unit(&mut self) -> f64 {
        (self.next() >> 11) as f64 / (1u64 << 53) as f64
    }
    fn below(&mut self, n: usize) -> usize {
        (self.next() % n as u64) as usize
    }
    fn range(&mut self, a: f64, b: f64) -> f64 {
        a + (b - a) * self.unit()
    }
    fn gauss(&mut self) -> f64 {
        let (u, v) = (self.unit().max(1e-12), self.unit());
        (-2.0 * u.ln()).sqrt() * (2.0 * PI * v).cos()
    }
}

#[derive(Clone, Copy, Debug)]
struct Seg {
    a: (f64, f64),
    b: (f64, f64),
}

/// An axis-aligned rectangle with the name of the place it is.
#[derive(Clone, Debug)]
struct Area {
    x0: f64,
    y0: f64,
    x1: f64,
    y1: f64,
    name: String,
    kind: &'static str,
}

impl Area {
    fn contains(&self, x: f64, y: f64) -> bool {
        x >= self.x0 && x <= self.x1 && y >= self.y0 && y <= self.y1
    }
}

struct Room {
    /// The door's point on the corridor's centre line, and the room's centre.
    door: (f64, f64),
    centre: (f64, f64),
}

pub struct Plan {
    walls: Vec<Seg>,
    areas: Vec<Area>,
    nodes: Vec<(f64, f64)>,
    /// Adjacency: neighbour node and the rooms along that corridor.
    links: Vec<Vec<usize>>,
    rooms: std::collections::HashMap<(usize, usize), Vec<Room>>,
}

/// Walls along one side of a corridor from `from` to `to` (along x or y), with gaps.
fn wall_with_gaps(horizontal: bool, fixed: f64, from: f64, to: f64, mut gaps: Vec<(f64, f64)>, out: &mut Vec<Seg>) {
    gaps.sort_by(|a, b| a.0.total_cmp(&b.0));
    let mut at = from;
    let mut push = |a: f64, b: f64| {
        if b - a > 1e-6 {
            out.push(if horizontal { Seg { a: (a, fixed), b: (b, fixed) } } else { Seg { a: (fixed, a), b: (fixed, b) } });
        }
    };
    for (g0, g1) in gaps {
        push(at, g0);
        at = g1;
    }
    push(at, to);
}

impl Plan {
    pub fn generate(rng: &mut Rng) -> Plan {
        let (cols, rows) = (3 + rng.below(2), 2 + rng.below(2));
        let spacing = rng.range(18.0, 24.0);
        let nodes: Vec<(f64, f64)> = (0..rows).flat_map(|r| (0..cols).map(move |c| (c as f64 * spacing, r as f64 * spacing))).collect();
        let id = |c: usize, r: usize| r * cols + c;
        let mut edges: Vec<(usize, usize)> = Vec::new();
        for r in 0..rows {
            for c in 0..cols {
                if c + 1 < cols {
                    edges.push((id(c, r), id(c + 1, r)));
                }
                if r + 1 < rows {
                    edges.push((id(c, r), id(c, r + 1)));
                }
            }
        }
        // A random spanning tree (Kruskal over shuffled edges), then a third of the rest.
        for i in (1..edges.len()).rev() {
            edges.swap(i, rng.below(i + 1));
        }
        let mut parent: Vec<usize> = (0..nodes.len()).collect();
        fn root(p: &mut [usize], mut i: usize) -> usize {
            while p[i] != i {
                p[i] = p[p[i]];
                i = p[i];
            }
            i
        }
        let mut used = Vec::new();
        for &(a, b) in &edges {
            let (ra, rb) = (root(&mut parent, a), root(&mut parent, b));
            if ra != rb {
                parent[ra] = rb;
                used.push((a, b));
            } else if rng.unit() < 0.35 {
                used.push((a, b));
            }
        }
        let mut links = vec![Vec::new(); nodes.len()];
        for &(a, b) in &used {
            links[a].push(b);
            links[b].push(a);
        }
        let lobby = rng.below(nodes.len());
        let half = |n: usize| if n == lobby { LOBBY_HALF } else { CORRIDOR_HALF };
        let mut plan = Plan { walls: Vec::new(), areas: Vec::new(), nodes: nodes.clone(), links: links.clone(), rooms: Default::default() };
        let mut room_no = 0;
        for &(a, b) in &used {
            let (a, b) = if nodes[a] <= nodes[b] { (a, b) } else { (b, a) };
            let horizontal = (nodes[a].1 - nodes[b].1).abs() < 1e-9;
            let (p, q) = if horizontal { (nodes[a].0, nodes[b].0) } else { (nodes[a].1, nodes[b].1) };
            let c = if horizontal { nodes[a].1 } else { nodes[a].0 };
            let (from, to) = (p + half(a), q - half(b));
            // Rooms: clear of the junctions by more than a room's depth, so rooms of
            // crossing corridors never overlap.
            let (lo, hi) = (p + half(a) + ROOM_DEPTH + 1.5, q - half(b) - ROOM_DEPTH - 1.5);
            let mut gaps = [Vec::new(), Vec::new()];
            let mut rooms = Vec::new();
            let mut at = lo;
            while at + 3.0 <= hi {
                let width = rng.range(3.0, 6.0).min(hi - at);
                if width >= 3.0 && rng.unit() < 0.7 {
                    let side = rng.below(2);
                    let sign = if side == 0 { 1.0 } else { -1.0 };
                    let door_at = at + rng.range(0.3, width - DOOR - 0.3);
                    gaps[side].push((door_at, door_at + DOOR));
                    let (w0, w1) = (c + sign * CORRIDOR_HALF, c + sign * (CORRIDOR_HALF + ROOM_DEPTH));
                    // The room's three other walls.
                    let segs = if horizontal {
                        [Seg { a: (at, w0), b: (at, w1) }, Seg { a: (at, w1), b: (at + width, w1) }, Seg { a: (at + width, w1), b: (at + width, w0) }]
                    } else {
                        [Seg { a: (w0, at), b: (w1, at) }, Seg { a: (w1, at), b: (w1, at + width) }, Seg { a: (w1, at + width), b: (w0, at + width) }]
                    };
                    plan.walls.extend(segs);
                    let (m0, m1) = (w0.min(w1), w0.max(w1));
                    let name = format!("room-{room_no}");
                    room_no += 1;
                    plan.areas.push(if horizontal {
                        Area { x0: at, y0: m0, x1: at + width, y1: m1, name, kind: "room" }
                    } else {
                        Area { x0: m0, y0: at, x1: m1, y1: at + width, name, kind: "room" }
                    });
                    let mid = door_at + DOOR / 2.0;
                    let depth = c + sign * (CORRIDOR_HALF + ROOM_DEPTH / 2.0);
                    rooms.push(if horizontal { Room { door: (mid, c), centre: (mid, depth) } } else { Room { door: (c, mid), centre: (depth, mid) } });
                }
                at += width + 0.5;
            }
            for (side, g) in gaps.into_iter().enumerate() {
                let off = if side == 0 { CORRIDOR_HALF } else { -CORRIDOR_HALF };
                wall_with_gaps(horizontal, c + off, from, to, g, &mut plan.walls);
            }
            let name = format!("corridor-{a}-{b}");
            plan.areas.push(if horizontal {
                Area { x0: from, y0: c - CORRIDOR_HALF, x1: to, y1: c + CORRIDOR_HALF, name, kind: "corridor" }
            } else {
                Area { x0: c - CORRIDOR_HALF, y0: from, x1: c + CORRIDOR_HALF, y1: to, name, kind: "corridor" }
            });
            plan.rooms.insert((a, b), rooms);
        }
        // Junction boxes: a wall across each side without a corridor; a lobby's sides keep
        // the corridor's opening only.
        for (n, &(x, y)) in nodes.iter().enumerate() {
            let h = half(n);
            // Whether a corridor leaves this junction in direction (dx, dy).
            let has = |dx: f64, dy: f64| {
                links[n].iter().any(|&m| {
                    let (ex, ey) = (nodes[m].0 - x, nodes[m].1 - y);
                    ex * dx + ey * dy > 1e-9 && (ex * dy - ey * dx).abs() < 1e-9
                })
            };
            for (dx, dy) in [(1.0, 0.0), (-1.0, 0.0), (0.0, 1.0), (0.0, -1.0)] {
                let horizontal_side = dx == 0.0; // the side facing ±y runs along x
                let fixed = if horizontal_side { y + dy * h } else { x + dx * h };
                let (from, to) = if horizontal_side { (x - h, x + h) } else { (y - h, y + h) };
                let centre = if horizontal_side { x } else { y };
                let gaps = if has(dx, dy) { vec![(centre - CORRIDOR_HALF, centre + CORRIDOR_HALF)] } else { vec![] };
                wall_with_gaps(horizontal_side, fixed, from, to, gaps, &mut plan.walls);
            }
            let kind = if n == lobby {
                "lobby"
            } else {
                match links[n].len() {
                    1 => "dead-end",
                    2 if (nodes[links[n][0]].0 - nodes[links[n][1]].0).abs() < 1e-9 || (nodes[links[n][0]].1 - nodes[links[n][1]].1).abs() < 1e-9 => "straight",
                    2 => "corner",
                    3 => "t-junction",
                    _ => "crossing",
                }
            };
            let name = if n == lobby { "lobby".to_string() } else { format!("junction-{n}") };
            plan.areas.push(Area { x0: x - h, y0: y - h, x1: x + h, y1: y + h, name, kind });
        }
        plan
    }

    /// The place a position is in (rooms first: their walls touch the corridors').
    fn place(&self, x: f64, y: f64) -> (&str, &str) {
        let order = ["room", "lobby", "corridor"];
        for kind in order {
            if let Some(a) = self.areas.iter().find(|a| a.kind == kind && a.contains(x, y)) {
                return (&a.name, a.kind);
            }
        }
        self.areas.iter().find(|a| a.contains(x, y)).map(|a| (a.name.as_str(), a.kind)).unwrap_or(("outside", "outside"))
    }

    /// Distance along a ray to the nearest wall, if within MAX_RANGE.
    fn cast(&self, ox: f64, oy: f64, a: f64) -> Option<f64> {
        let (dx, dy) = (a.cos(), a.sin());
        let mut best: Option<f64> = None;
        for s in &self.walls {
            let (ex, ey) = (s.b.0 - s.a.0, s.b.1 - s.a.1);
            let den = dx * ey - dy * ex;
            if den.abs() < 1e-12 {
                continue;
            }
            let (wx, wy) = (s.a.0 - ox, s.a.1 - oy);
            let t = (wx * ey - wy * ex) / den;
            let u = (wx * dy - wy * dx) / den;
            if t > 1e-6 && (-1e-9..=1.0 + 1e-9).contains(&u) && best.is_none_or(|b| t < b) {
                best = Some(t);
            }
        }
        best.filter(|&t| t <= MAX_RANGE)
    }
}

/// The robot's path: poses a step apart, walking the corridor graph at random.
fn trajectory(plan: &Plan, rng: &mut Rng, n: usize) -> Vec<(f64, f64, f64)> {
    let mut poses: Vec<(f64, f64, f64)> = Vec::with_capacity(n);
    let mut at = rng.below(plan.nodes.len());
    let mut prev = usize::MAX;
    let mut heading = 0.0f64;
    let mut pos = plan.nodes[at];
    // Walks to a point: turn on the spot, then straight steps.
    let go = |to: (f64, f64), pos: &mut (f64, f64), heading: &mut f64, poses: &mut Vec<(f64, f64, f64)>, rng: &mut Rng| {
        let (dx, dy) = (to.0 - pos.0, to.1 - pos.1);
        let dist = dx.hypot(dy);
        if dist < 1e-9 {
            return;
        }
        let want = dy.atan2(dx);
        let mut turn = (want - *heading + PI).rem_euclid(2.0 * PI) - PI;
        while turn.abs() > TURN_RAD && poses.len() < n {
            *heading += TURN_RAD * turn.signum();
            turn -= TURN_RAD * turn.signum();
            poses.push((pos.0, pos.1, *heading));
        }
        *heading = want;
        let steps = (dist / STEP_M).ceil() as usize;
        for i in 1..=steps {
            if poses.len() >= n {
                return;
            }
            let f = i as f64 / steps as f64;
            // A little wobble across the corridor, as a real robot's path has.
            let wob = 0.1 * rng.gauss();
            let (x, y) = (pos.0 + dx * f - wob * want.sin(), pos.1 + dy * f + wob * want.cos());
            poses.push((x, y, want + 0.02 * rng.gauss()));
        }
        *pos = to;
    };
    while poses.len() < n {
        let choices: Vec<usize> = plan.links[at].iter().copied().filter(|&m| m != prev || plan.links[at].len() == 1).collect();
        let next = choices[rng.below(choices.len())];
        let key = if plan.nodes[at] <= plan.nodes[next] { (at, next) } else { (next, at) };
        let mut stops: Vec<&Room> = plan.rooms.get(&key).map(|r| r.iter().filter(|_| rng.unit() < 0.3).collect()).unwrap_or_default();
        // Visit the chosen rooms in the order we pass them.
        let start = plan.nodes[at];
        stops.sort_by(|a, b| (a.door.0 - start.0).hypot(a.door.1 - start.1).total_cmp(&(b.door.0 - start.0).hypot(b.door.1 - start.1)));
        for r in stops {
            go(r.door, &mut pos, &mut heading, &mut poses, rng);
            go(r.centre, &mut pos, &mut heading, &mut poses, rng);
            go(r.door, &mut pos, &mut heading, &mut poses, rng);
        }
        go(plan.nodes[next], &mut pos, &mut heading, &mut poses, rng);
        prev = at;
        at = next;
    }
    poses.truncate(n);
    poses
}

pub struct Summary {
    pub scans: usize,
    pub places: usize,
    pub labels: PathBuf,
}

/// The sidecar of a log: `FILE.places.csv`.
pub fn labels_path(out: &Path) -> PathBuf {
    let mut s = out.as_os_str().to_owned();
    s.push(".places.csv");
    PathBuf::from(s)
}

pub fn run(out: &Path, scans: usize, seed: u64) -> Result<Summary, String> {
    let mut rng = Rng::new(seed);
    let plan = Plan::generate(&mut rng);
    let poses = trajectory(&plan, &mut rng, scans);
    let io = |e: std::io::Error| format!("{}: {e}", out.display());
    let mut log = std::io::BufWriter::new(std::fs::File::create(out).map_err(io)?);
    let labels = labels_path(out);
    let lio = |e: std::io::Error| format!("{}: {e}", labels.display());
    let mut csv = std::io::BufWriter::new(std::fs::File::create(&labels).map_err(lio)?);
    writeln!(log, "# CARMEN Logfile\n# written by l2v simulate --seed {seed} --scans {scans}: a generated floor plan, true poses\n# place labels: {}", labels.file_name().map(|f| f.to_string_lossy()).unwrap_or_default()).map_err(io)?;
    writeln!(csv, "seq,x,y,theta,place,kind").map_err(lio)?;
    let mut places = std::collections::HashSet::new();
    for (seq, &(x, y, th)) in poses.iter().enumerate() {
        let mut line = format!("FLASER {BEAMS}");
        for i in 0..BEAMS {
            let a = th - FRAC_PI_2 + i as f64 * PI / 180.0;
            let r = match plan.cast(x, y, a) {
                Some(d) => (d + 0.01 * rng.gauss()).max(0.01),
                None => NO_RETURN,
            };
            line += &format!(" {r:.3}");
        }
        let t = 1_700_000_000.0 + seq as f64 * 0.1;
        line += &format!(" {x:.4} {y:.4} {th:.4} {x:.4} {y:.4} {th:.4} {t:.3} l2v-sim {t:.3}");
        writeln!(log, "{line}").map_err(io)?;
        let (name, kind) = plan.place(x, y);
        places.insert(name.to_string());
        writeln!(csv, "{seq},{x:.4},{y:.4},{th:.4},{name},{kind}").map_err(lio)?;
    }
    log.flush().map_err(io)?;
    csv.flush().map_err(lio)?;
    Ok(Summary { scans: poses.len(), places: places.len(), labels })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rays_hit_the_nearest_wall() {
        let plan = Plan { walls: vec![Seg { a: (2.0, -1.0), b: (2.0, 1.0) }, Seg { a: (5.0, -1.0), b: (5.0, 1.0) }], areas: vec![], nodes: vec![], links: vec![], rooms: Default::default() };
        assert!((plan.cast(0.0, 0.0, 0.0).unwrap() - 2.0).abs() < 1e-9);
        assert!(plan.cast(0.0, 0.0, PI).is_none());
        assert!((plan.cast(0.0, 0.0, (1.0f64).atan2(2.0)).unwrap() - 5f64.sqrt()).abs() < 1e-9, "a wall's end point counts");
    }

    #[test]
    fn the_robot_stays_inside_the_building() {
        for seed in 0..5 {
            let mut rng = Rng::new(seed);
            let plan = Plan::generate(&mut rng);
            let poses = trajectory(&plan, &mut rng, 600);
            assert_eq!(poses.len(), 600);
            let outside = poses.iter().filter(|p| plan.place(p.0, p.1).0 == "outside").count();
            assert_eq!(outside, 0, "seed {seed}");
            // Every beam hits a wall or is a no return; none starts inside a wall.
            let (x, y, t) = poses[300];
            assert!((0..BEAMS).all(|i| plan.cast(x, y, t + i as f64 * 0.01).is_none_or(|d| d > 0.05)));
        }
    }
}
