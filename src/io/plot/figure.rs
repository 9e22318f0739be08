//! A figure: shapes laid out once (rectangles, lines, polylines, text), written either as
//! SVG text or rasterised to PNG with a built-in 5×7 pixel font, so that both files show
//! the same thing and no font or system library is needed. A shape may carry a mark (a
//! class, data attributes and a tooltip) that only the SVG keeps, for pages and tests to
//! find it by.

use super::PlotError;

pub type Rgb = [u8; 3];

pub const BLACK: Rgb = [0, 0, 0];
pub const WHITE: Rgb = [255, 255, 255];

/// What the SVG adds to a shape: its class, `data-` attributes and a tooltip.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Mark {
    pub class: String,
    /// (name after `data-`, value).
    pub data: Vec<(String, String)>,
    pub title: String,
}

#[derive(Debug, Clone)]
pub enum Shape {
    Rect {
        x: f64,
        y: f64,
        w: f64,
        h: f64,
        fill: Rgb,
        mark: Option<Box<Mark>>,
    },
    /// `dash`: dashed, with dashes and gaps of this length.
    Line {
        x1: f64,
        y1: f64,
        x2: f64,
        y2: f64,
        stroke: Rgb,
        width: f64,
        dash: Option<f64>,
    },
    Polyline {
        points: Vec<(f64, f64)>,
        stroke: Rgb,
        width: f64,
    },
    /// `scale`: pixel size of the 5×7 font; `anchor`: −1 start, 0 middle, 1 end;
    /// `vertical`: rotated 90° counter-clockwise.
    Text {
        x: f64,
        y: f64,
        text: String,
        scale: u32,
        anchor: i8,
        vertical: bool,
        fill: Rgb,
    },
}

impl Shape {
    /// The shape `dy` lower.
    fn moved_down(mut self, dy: f64) -> Shape {
        match &mut self {
            Shape::Rect { y, .. } | Shape::Text { y, .. } => *y += dy,
            Shape::Line { y1, y2, .. } => (*y1, *y2) = (*y1 + dy, *y2 + dy),
            Shape::Polyline { points, .. } => points.iter_mut().for_each(|p| p.1 += dy),
        }
        self
    }

    /// A plain rectangle.
    pub fn rect(x: f64, y: f64, w: f64, h: f64, fill: Rgb) -> Shape {
        Shape::Rect {
            x,
            y,
            w,
            h,
            fill,
            mark: None,
        }
    }

    /// A line.
    pub fn line(x1: f64, y1: f64, x2: f64, y2: f64, stroke: Rgb, width: f64) -> Shape {
        Shape::Line {
            x1,
            y1,
            x2,
            y2,
            stroke,
            width,
            dash: None,
        }
    }

    /// Black text, horizontal.
    pub fn text(x: f64, y: f64, text: impl Into<String>, scale: u32, anchor: i8) -> Shape {
        Shape::Text {
            x,
            y,
            text: text.into(),
            scale,
            anchor,
            vertical: false,
            fill: BLACK,
        }
    }
}

/// A figure of `w` × `h` pixels.
#[derive(Debug, Clone)]
pub struct Figure {
    pub w: f64,
    pub h: f64,
    pub shapes: Vec<Shape>,
    /// The SVG root's class (for a page's style sheet), and its accessible name.
    pub class: String,
    pub label: String,
}

fn hex(c: Rgb) -> String {
    format!("#{:02x}{:02x}{:02x}", c[0], c[1], c[2])
}

/// `s` with the five characters that carry meaning in markup replaced by their entities:
/// safe as text and as attribute values in SVG and HTML alike.
pub fn escape(s: &str) -> String {
    let mut out = String::with_capacity(s.len());
    for c in s.chars() {
        match c {
            '&' => out.push_str("&amp;"),
            '<' => out.push_str("&lt;"),
            '>' => out.push_str("&gt;"),
            '"' => out.push_str("&quot;"),
            '\'' => out.push_str("&#39;"),
            _ => out.push(c),
        }
    }
    out
}

impl Figure {
    pub fn new(w: f64, h: f64) -> Figure {
        Figure {
            w,
            h,
            shapes: Vec::new(),
            class: String::new(),
            label: String::new(),
        }
    }

    /// The figures one below the other, as wide as the widest.
    pub fn stack(figures: Vec<Figure>) -> Figure {
        let w = figures.iter().map(|f| f.w).fold(0.0, f64::max);
        let mut out = Figure::new(w, 0.0);
        for f in figures {
            let dy = out.h;
            out.shapes
                .extend(f.shapes.into_iter().map(|s| s.moved_down(dy)));
            out.h += f.h;
            if out.class.is_empty() {
                (out.class, out.label) = (f.class, f.label);
            }
        }
        out
    }

    /// The figure as SVG.
    pub fn svg(&self) -> String {
        use std::fmt::Write;
        let (w, h) = (self.w, self.h);
        let mut s = String::new();
        let class = if self.class.is_empty() {
            String::new()
        } else {
            format!(r#" class="{}""#, escape(&self.class))
        };
        let label = if self.label.is_empty() {
            String::new()
        } else {
            format!(r#" role="img" aria-label="{}""#, escape(&self.label))
        };
        let _ = writeln!(
            s,
            r#"<svg xmlns="http://www.w3.org/2000/svg" width="{w}" height="{h}" viewBox="0 0 {w} {h}" shape-rendering="crispEdges"{class}{label}>"#
        );
        for shape in &self.shapes {
            write_svg(&mut s, shape);
        }
        s.push_str("</svg>\n");
        s
    }

    /// The figure as PNG (8-bit RGB).
    pub fn png(&self) -> Result<Vec<u8>, PlotError> {
        let (w, h) = (self.w.ceil() as usize, self.h.ceil() as usize);
        let mut img = Raster {
            w,
            h,
            px: vec![255; w * h * 3],
        };
        for shape in &self.shapes {
            img.draw(shape);
        }
        let mut out = Vec::new();
        {
            let mut enc = png::Encoder::new(&mut out, w as u32, h as u32);
            enc.set_color(png::ColorType::Rgb);
            enc.set_depth(png::BitDepth::Eight);
            let mut writer = enc
                .write_header()
                .map_err(|e| PlotError::Png(e.to_string()))?;
            writer
                .write_image_data(&img.px)
                .map_err(|e| PlotError::Png(e.to_string()))?;
        }
        Ok(out)
    }
}

fn write_svg(s: &mut String, shape: &Shape) {
    use std::fmt::Write;
    match shape {
        Shape::Rect {
            x,
            y,
            w,
            h,
            fill,
            mark,
        } => {
            let (open, close) = match mark {
                None => (String::new(), "/>".to_string()),
                Some(m) => {
                    let mut a = format!(r#" class="{}""#, escape(&m.class));
                    for (k, v) in &m.data {
                        let _ = write!(a, r#" data-{}="{}""#, escape(k), escape(v));
                    }
                    (a, format!("><title>{}</title></rect>", escape(&m.title)))
                }
            };
            let _ = writeln!(
                s,
                r#"<rect x="{x:.2}" y="{y:.2}" width="{:.2}" height="{:.2}" fill="{}"{open}{close}"#,
                w + 0.3,
                h + 0.3,
                hex(*fill)
            );
        }
        Shape::Line {
            x1,
            y1,
            x2,
            y2,
            stroke,
            width,
            dash,
        } => {
            let dash = dash
                .map(|d| format!(r#" stroke-dasharray="{d} {d}""#))
                .unwrap_or_default();
            let _ = writeln!(
                s,
                r#"<line x1="{x1:.2}" y1="{y1:.2}" x2="{x2:.2}" y2="{y2:.2}" stroke="{}" stroke-width="{width}"{dash} shape-rendering="geometricPrecision"/>"#,
                hex(*stroke)
            );
        }
        Shape::Polyline {
            points,
            stroke,
            width,
        } => {
            let mut p = String::with_capacity(points.len() * 14);
            for (x, y) in points {
                let _ = write!(p, "{x:.1},{y:.1} ");
            }
            let _ = writeln!(
                s,
                r#"<polyline points="{}" fill="none" stroke="{}" stroke-width="{width}" stroke-linejoin="round" shape-rendering="geometricPrecision"/>"#,
                p.trim_end(),
                hex(*stroke)
            );
        }
        Shape::Text {
            x,
            y,
            text,
            scale,
            anchor,
            vertical,
            fill,
        } => {
            let anchor = match anchor {
                -1 => "start",
                0 => "middle",
                _ => "end",
            };
            let size = 8 * scale;
            let baseline = y + 7.0 * *scale as f64;
            let transform = if *vertical {
                format!(r#" transform="rotate(-90 {x:.2} {y:.2})""#)
            } else {
                String::new()
            };
            let ty = if *vertical {
                y + 3.5 * *scale as f64
            } else {
                baseline
            };
            let _ = writeln!(
                s,
                r#"<text x="{x:.2}" y="{ty:.2}" font-family="sans-serif" font-size="{size}" text-anchor="{anchor}" fill="{}"{transform}>{}</text>"#,
                hex(*fill),
                escape(text)
            );
        }
    }
}

struct Raster {
    w: usize,
    h: usize,
    px: Vec<u8>,
}

impl Raster {
    fn draw(&mut self, shape: &Shape) {
        match shape {
            Shape::Rect {
                x, y, w, h, fill, ..
            } => self.rect(*x, *y, *w, *h, *fill),
            Shape::Line {
                x1,
                y1,
                x2,
                y2,
                stroke,
                width,
                dash,
            } => {
                let Some(dash) = dash else {
                    return self.line(*x1, *y1, *x2, *y2, *stroke, *width);
                };
                let len = ((x2 - x1).powi(2) + (y2 - y1).powi(2)).sqrt().max(1e-9);
                let n = (len / (2.0 * dash)).ceil().max(1.0) as usize;
                let at = |t: f64| (x1 + t * (x2 - x1), y1 + t * (y2 - y1));
                for k in 0..n {
                    let t0 = (2 * k) as f64 * dash / len;
                    let t1 = ((2 * k + 1) as f64 * dash / len).min(1.0);
                    let ((a, b), (c, d)) = (at(t0), at(t1));
                    self.line(a, b, c, d, *stroke, *width);
                }
            }
            Shape::Polyline {
                points,
                stroke,
                width,
            } => {
                for w in points.windows(2) {
                    self.line(w[0].0, w[0].1, w[1].0, w[1].1, *stroke, *width);
                }
            }
            Shape::Text {
                x,
                y,
                text,
                scale,
                anchor,
                vertical,
                fill,
            } => self.text(*x, *y, text, *scale, *anchor, *vertical, *fill),
        }
    }

    fn put(&mut self, x: i64, y: i64, c: Rgb) {
        if x >= 0 && y >= 0 && (x as usize) < self.w && (y as usize) < self.h {
            let o = (y as usize * self.w + x as usize) * 3;
            self.px[o..o + 3].copy_from_slice(&c);
        }
    }

    fn rect(&mut self, x: f64, y: f64, w: f64, h: f64, c: Rgb) {
        let (x0, y0) = (x.round() as i64, y.round() as i64);
        let (x1, y1) = ((x + w).round() as i64, (y + h).round() as i64);
        for yy in y0..y1.max(y0 + 1) {
            for xx in x0..x1.max(x0 + 1) {
                self.put(xx, yy, c);
            }
        }
    }

    fn line(&mut self, x1: f64, y1: f64, x2: f64, y2: f64, c: Rgb, width: f64) {
        let len = ((x2 - x1).powi(2) + (y2 - y1).powi(2)).sqrt();
        let steps = (len * 2.0).ceil().max(1.0) as usize;
        let r = (width / 2.0).max(0.5);
        for k in 0..=steps {
            let t = k as f64 / steps as f64;
            let (x, y) = (x1 + t * (x2 - x1), y1 + t * (y2 - y1));
            self.rect(x - r + 0.5, y - r + 0.5, 2.0 * r - 1.0, 2.0 * r - 1.0, c);
        }
    }

    #[allow(clippy::too_many_arguments)]
    fn text(
        &mut self,
        x: f64,
        y: f64,
        text: &str,
        scale: u32,
        anchor: i8,
        vertical: bool,
        fill: Rgb,
    ) {
        let s = scale as i64;
        let advance = 6 * s;
        let width = text.chars().count() as i64 * advance - s;
        let start = match anchor {
            -1 => 0,
            0 => -width / 2,
            _ => -width,
        };
        for (n, ch) in text.chars().enumerate() {
            let rows = glyph(ch);
            for (r, bits) in rows.iter().enumerate() {
                for col in 0..5 {
                    if bits & (0b10000 >> col) == 0 {
                        continue;
                    }
                    for dy in 0..s {
                        for dx in 0..s {
                            // Along the text (u) and down the glyph (v).
                            let u = start + n as i64 * advance + col * s + dx;
                            let v = r as i64 * s + dy;
                            let (px, py) = if vertical {
                                (x as i64 + v - 3 * s, y as i64 - u)
                            } else {
                                (x as i64 + u, y as i64 + v)
                            };
                            self.put(px, py, fill);
                        }
                    }
                }
            }
        }
    }
}

/// 5×7 glyphs, rows top to bottom, bit 4 the leftmost column. Lower case is drawn as
/// upper case; characters without a glyph are drawn as a box.
fn glyph(c: char) -> [u8; 7] {
    match c.to_ascii_uppercase() {
        '0' => [0x0E, 0x11, 0x13, 0x15, 0x19, 0x11, 0x0E],
        '1' => [0x04, 0x0C, 0x04, 0x04, 0x04, 0x04, 0x0E],
        '2' => [0x0E, 0x11, 0x01, 0x02, 0x04, 0x08, 0x1F],
        '3' => [0x1F, 0x02, 0x04, 0x02, 0x01, 0x11, 0x0E],
        '4' => [0x02, 0x06, 0x0A, 0x12, 0x1F, 0x02, 0x02],
        '5' => [0x1F, 0x10, 0x1E, 0x01, 0x01, 0x11, 0x0E],
        '6' => [0x06, 0x08, 0x10, 0x1E, 0x11, 0x11, 0x0E],
        '7' => [0x1F, 0x01, 0x02, 0x04, 0x08, 0x08, 0x08],
        '8' => [0x0E, 0x11, 0x11, 0x0E, 0x11, 0x11, 0x0E],
        '9' => [0x0E, 0x11, 0x11, 0x0F, 0x01, 0x02, 0x0C],
        'A' => [0x0E, 0x11, 0x11, 0x1F, 0x11, 0x11, 0x11],
        'B' => [0x1E, 0x11, 0x11, 0x1E, 0x11, 0x11, 0x1E],
        'C' => [0x0E, 0x11, 0x10, 0x10, 0x10, 0x11, 0x0E],
        'D' => [0x1C, 0x12, 0x11, 0x11, 0x11, 0x12, 0x1C],
        'E' => [0x1F, 0x10, 0x10, 0x1E, 0x10, 0x10, 0x1F],
        'F' => [0x1F, 0x10, 0x10, 0x1E, 0x10, 0x10, 0x10],
        'G' => [0x0E, 0x11, 0x10, 0x17, 0x11, 0x11, 0x0F],
        'H' => [0x11, 0x11, 0x11, 0x1F, 0x11, 0x11, 0x11],
        'I' => [0x0E, 0x04, 0x04, 0x04, 0x04, 0x04, 0x0E],
        'J' => [0x07, 0x02, 0x02, 0x02, 0x02, 0x12, 0x0C],
        'K' => [0x11, 0x12, 0x14, 0x18, 0x14, 0x12, 0x11],
        'L' => [0x10, 0x10, 0x10, 0x10, 0x10, 0x10, 0x1F],
        'M' => [0x11, 0x1B, 0x15, 0x15, 0x11, 0x11, 0x11],
        'N' => [0x11, 0x11, 0x19, 0x15, 0x13, 0x11, 0x11],
        'O' => [0x0E, 0x11, 0x11, 0x11, 0x11, 0x11, 0x0E],
        'P' => [0x1E, 0x11, 0x11, 0x1E, 0x10, 0x10, 0x10],
        'Q' => [0x0E, 0x11, 0x11, 0x11, 0x15, 0x12, 0x0D],
        'R' => [0x1E, 0x11, 0x11, 0x1E, 0x14, 0x12, 0x11],
        'S' => [0x0F, 0x10, 0x10, 0x0E, 0x01, 0x01, 0x1E],
        'T' => [0x1F, 0x04, 0x04, 0x04, 0x04, 0x04, 0x04],
        'U' => [0x11, 0x11, 0x11, 0x11, 0x11, 0x11, 0x0E],
        'V' => [0x11, 0x11, 0x11, 0x0A, 0x0A, 0x04, 0x04],
        'W' => [0x11, 0x11, 0x11, 0x15, 0x15, 0x15, 0x0A],
        'X' => [0x11, 0x11, 0x0A, 0x04, 0x0A, 0x11, 0x11],
        'Y' => [0x11, 0x11, 0x11, 0x0A, 0x04, 0x04, 0x04],
        'Z' => [0x1F, 0x01, 0x02, 0x04, 0x08, 0x10, 0x1F],
        '.' => [0x00, 0x00, 0x00, 0x00, 0x00, 0x0C, 0x0C],
        ',' => [0x00, 0x00, 0x00, 0x00, 0x0C, 0x04, 0x08],
        '%' => [0x18, 0x19, 0x02, 0x04, 0x08, 0x13, 0x03],
        '-' => [0x00, 0x00, 0x00, 0x1F, 0x00, 0x00, 0x00],
        '+' => [0x00, 0x04, 0x04, 0x1F, 0x04, 0x04, 0x00],
        '=' => [0x00, 0x00, 0x1F, 0x00, 0x1F, 0x00, 0x00],
        ':' => [0x00, 0x0C, 0x0C, 0x00, 0x0C, 0x0C, 0x00],
        '/' => [0x00, 0x01, 0x02, 0x04, 0x08, 0x10, 0x00],
        '(' => [0x02, 0x04, 0x08, 0x08, 0x08, 0x04, 0x02],
        ')' => [0x08, 0x04, 0x02, 0x02, 0x02, 0x04, 0x08],
        '_' => [0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x1F],
        '×' => [0x00, 0x11, 0x0A, 0x04, 0x0A, 0x11, 0x00],
        ' ' => [0; 7],
        _ => [0x1F, 0x11, 0x11, 0x11, 0x11, 0x11, 0x1F],
    }
}
