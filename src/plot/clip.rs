//! Clipping polylines to a panel's plotting rectangle (Liang–Barsky), so that a series that
//! leaves the axis range is drawn up to the frame and not past it.

type Pt = (f64, f64);

/// Liang–Barsky clip of segment a→b to the rectangle; returns the visible part and
/// whether it starts at a / ends at b.
fn clip_segment(
    a: Pt,
    b: Pt,
    (xmin, xmax, ymin, ymax): (f64, f64, f64, f64),
) -> Option<(Pt, Pt, bool, bool)> {
    let (dx, dy) = (b.0 - a.0, b.1 - a.1);
    let (mut t0, mut t1) = (0.0_f64, 1.0_f64);
    for (p, q) in [
        (-dx, a.0 - xmin),
        (dx, xmax - a.0),
        (-dy, a.1 - ymin),
        (dy, ymax - a.1),
    ] {
        if p == 0.0 {
            if q < 0.0 {
                return None;
            }
        } else {
            let r = q / p;
            if p < 0.0 {
                if r > t1 {
                    return None;
                }
                t0 = t0.max(r);
            } else {
                if r < t0 {
                    return None;
                }
                t1 = t1.min(r);
            }
        }
    }
    let at = |t: f64| {
        if t == 0.0 {
            a
        } else if t == 1.0 {
            b
        } else {
            (a.0 + t * dx, a.1 + t * dy)
        }
    };
    Some((at(t0), at(t1), t0 == 0.0, t1 == 1.0))
}

/// Clips a polyline to a rectangle, splitting it where it leaves and re-enters.
pub(crate) fn clip_polyline(
    pts: &[(f64, f64)],
    rect: (f64, f64, f64, f64),
) -> Vec<Vec<(f64, f64)>> {
    let (x0, x1, y0, y1) = rect;
    if pts.len() == 1 {
        let (x, y) = pts[0];
        return if x >= x0 && x <= x1 && y >= y0 && y <= y1 {
            vec![pts.to_vec()]
        } else {
            Vec::new()
        };
    }
    let mut out = Vec::new();
    let mut cur: Vec<(f64, f64)> = Vec::new();
    let mut open = false; // the previous visible piece ended at its segment's end
    for w in pts.windows(2) {
        match clip_segment(w[0], w[1], rect) {
            Some((p, q, from_a, to_b)) => {
                if !(open && from_a) {
                    if !cur.is_empty() {
                        out.push(std::mem::take(&mut cur));
                    }
                    cur.push(p);
                }
                cur.push(q);
                open = to_b;
            }
            None => open = false,
        }
    }
    if !cur.is_empty() {
        out.push(cur);
    }
    out
}
