//! ROS map_server maps: a YAML file naming an image and how to read it.
//!
//! ```yaml
//! image: willow.pgm
//! resolution: 0.05          # metres per pixel
//! origin: [-10.0, -20.0, 0.0]  # map frame pose of the lower-left pixel: x, y, yaw
//! negate: 0
//! occupied_thresh: 0.65
//! free_thresh: 0.196
//! mode: trinary             # optional: trinary (default), scale, raw
//! ```
//!
//! As in map_server, a pixel's occupancy probability is `p = (255 - v) / 255` (or `v / 255`
//! with `negate: 1`); in trinary mode `p > occupied_thresh` is occupied, `p < free_thresh` is
//! free, anything between is unknown. Row 0 of the image is the top (largest y) of the map.

use std::path::{Path, PathBuf};

use thiserror::Error;

/// What one cell is known to be.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Cell {
    Free,
    Occupied,
    Unknown,
}

/// How pixel values map to occupancy.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MapMode {
    Trinary,
    Scale,
    Raw,
}

/// A 2D occupancy map. Cell (column `i`, row `j`) covers
/// `[origin_x + i * res, origin_x + (i + 1) * res) x [origin_y + j * res, ...)`: row 0 is the
/// bottom of the map (the last image row).
#[derive(Debug, Clone, PartialEq)]
pub struct OccupancyMap {
    pub width: usize,
    pub height: usize,
    pub resolution_m: f64,
    /// Map-frame position of the lower-left corner of cell (0, 0).
    pub origin_x_m: f64,
    pub origin_y_m: f64,
    /// Yaw of the map origin; map_server allows it, most maps leave it 0.
    pub origin_yaw_rad: f64,
    /// Row-major from the bottom row.
    pub cells: Vec<Cell>,
}

/// Why a map could not be read or written.
#[derive(Debug, Error)]
pub enum MapError {
    #[error("cannot read {path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: line {line}: {reason}")]
    Yaml {
        path: PathBuf,
        line: usize,
        reason: String,
    },
    #[error("{path}: field {field} is {reason}")]
    Field {
        path: PathBuf,
        field: &'static str,
        reason: String,
    },
    #[error("cannot decode image {path}: {source}")]
    Image {
        path: PathBuf,
        source: image::ImageError,
    },
}

impl OccupancyMap {
    /// A map of `width` x `height` free cells.
    pub fn new_free(
        width: usize,
        height: usize,
        resolution_m: f64,
        origin_x_m: f64,
        origin_y_m: f64,
    ) -> Self {
        Self {
            width,
            height,
            resolution_m,
            origin_x_m,
            origin_y_m,
            origin_yaw_rad: 0.0,
            cells: vec![Cell::Free; width * height],
        }
    }

    pub fn get(&self, column: usize, row: usize) -> Cell {
        self.cells[row * self.width + column]
    }

    pub fn set(&mut self, column: usize, row: usize, cell: Cell) {
        self.cells[row * self.width + column] = cell;
    }

    /// The cell holding map point (x, y), if inside the map.
    pub fn cell_of(&self, x_m: f64, y_m: f64) -> Option<(usize, usize)> {
        cell_index(
            self.origin_x_m,
            self.origin_y_m,
            self.resolution_m,
            self.width,
            self.height,
            x_m,
            y_m,
        )
    }

    /// Centre of cell (column, row) in the map frame.
    pub fn cell_centre(&self, column: usize, row: usize) -> (f64, f64) {
        (
            self.origin_x_m + (column as f64 + 0.5) * self.resolution_m,
            self.origin_y_m + (row as f64 + 0.5) * self.resolution_m,
        )
    }

    /// Marks every cell whose centre lies in the axis-aligned rectangle as `cell`.
    pub fn fill_rect(&mut self, x0_m: f64, y0_m: f64, x1_m: f64, y1_m: f64, cell: Cell) {
        for row in 0..self.height {
            for column in 0..self.width {
                let (x, y) = self.cell_centre(column, row);
                if x >= x0_m.min(x1_m)
                    && x <= x0_m.max(x1_m)
                    && y >= y0_m.min(y1_m)
                    && y <= y0_m.max(y1_m)
                {
                    self.set(column, row, cell);
                }
            }
        }
    }

    /// Reads a map_server YAML file and the image it names (relative to the YAML's folder).
    pub fn load(yaml_path: &Path) -> Result<Self, MapError> {
        let text = std::fs::read_to_string(yaml_path).map_err(|source| MapError::Io {
            path: yaml_path.into(),
            source,
        })?;
        let meta = MapYaml::parse(&text, yaml_path)?;
        let image_path = yaml_path
            .parent()
            .unwrap_or(Path::new("."))
            .join(&meta.image);
        let image = image::open(&image_path)
            .map_err(|source| MapError::Image {
                path: image_path.clone(),
                source,
            })?
            .to_luma8();
        let (width, height) = (image.width() as usize, image.height() as usize);
        let mut map = Self::new_free(
            width,
            height,
            meta.resolution,
            meta.origin[0],
            meta.origin[1],
        );
        map.origin_yaw_rad = meta.origin[2];
        for (u, v, pixel) in image.enumerate_pixels() {
            let value = f64::from(pixel.0[0]);
            let occupancy = if meta.negate {
                value / 255.0
            } else {
                (255.0 - value) / 255.0
            };
            let cell = match meta.mode {
                // Raw: the pixel value is the occupancy in percent; values over 100 are unknown.
                MapMode::Raw if pixel.0[0] > 100 => Cell::Unknown,
                MapMode::Raw => threshold(f64::from(pixel.0[0]) / 100.0, &meta),
                // Scale keeps graded values between the thresholds in map_server; a three-state
                // cell reads them as unknown, as trinary does.
                MapMode::Trinary | MapMode::Scale => threshold(occupancy, &meta),
            };
            map.set(u as usize, height - 1 - v as usize, cell);
        }
        Ok(map)
    }

    /// Writes `<stem>.yaml` and `<stem>.pgm` (trinary: 0 occupied, 254 free, 205 unknown, as
    /// map_saver does): a binary PGM (`P5`), which every map_server reads. The image crate's
    /// PNM encoder would write a grey image as PAM (`P7`), which ROS 1's map_server (through
    /// SDL_image) cannot read.
    pub fn save(&self, yaml_path: &Path) -> Result<(), MapError> {
        let pgm_path = yaml_path.with_extension("pgm");
        let header = format!(
            "P5\n# CREATOR: lidarfleet {:.3} m/pix\n{} {}\n255\n",
            self.resolution_m, self.width, self.height
        );
        let mut pgm = Vec::with_capacity(header.len() + self.width * self.height);
        pgm.extend_from_slice(header.as_bytes());
        // The image's first row is the map's top (its highest y).
        for row in (0..self.height).rev() {
            pgm.extend((0..self.width).map(|column| match self.get(column, row) {
                Cell::Occupied => 0u8,
                Cell::Free => 254,
                Cell::Unknown => 205,
            }));
        }
        write_whole(&pgm_path, &pgm)?;
        let image_name = pgm_path
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        let yaml = format!(
            "image: {image_name}\nresolution: {}\norigin: [{}, {}, {}]\nnegate: 0\noccupied_thresh: 0.65\nfree_thresh: 0.196\n",
            self.resolution_m, self.origin_x_m, self.origin_y_m, self.origin_yaw_rad
        );
        write_whole(yaml_path, yaml.as_bytes())
    }
}

/// Writes `bytes` to `path` so that a reader sees the old file or the new one whole, never a
/// part of it: to a file beside it, then renamed over it. A service writing its grown map
/// every few seconds (`--write-extended-map`) is read by tools, and by a map_server, while it
/// runs; written in place, a reader could find the image cut short.
fn write_whole(path: &Path, bytes: &[u8]) -> Result<(), MapError> {
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let partial = path.with_file_name(format!(".{name}.partial"));
    let io = |source| MapError::Io {
        path: path.into(),
        source,
    };
    std::fs::write(&partial, bytes).map_err(io)?;
    std::fs::rename(&partial, path).map_err(io)
}

/// Column and row of the cell holding (x, y) in a grid of `width` x `height` cells of
/// `resolution_m` whose lower-left corner is at the origin; `None` outside the grid.
pub fn cell_index(
    origin_x_m: f64,
    origin_y_m: f64,
    resolution_m: f64,
    width: usize,
    height: usize,
    x_m: f64,
    y_m: f64,
) -> Option<(usize, usize)> {
    // Only non-negative (and not NaN) coordinates are in the grid, and for them truncation is
    // the floor: no `f64::floor`, a software routine on baseline x86-64 (no SSE4.1 rounding)
    // that made up a third of the simulator's ray-marching instructions.
    let i = (x_m - origin_x_m) / resolution_m;
    let j = (y_m - origin_y_m) / resolution_m;
    (i >= 0.0 && j >= 0.0 && (i as usize) < width && (j as usize) < height)
        .then_some((i as usize, j as usize))
}

fn threshold(occupancy: f64, meta: &MapYaml) -> Cell {
    if occupancy > meta.occupied_thresh {
        Cell::Occupied
    } else if occupancy < meta.free_thresh {
        Cell::Free
    } else {
        Cell::Unknown
    }
}

/// The fields of a map_server YAML file.
#[derive(Debug, Clone, PartialEq)]
struct MapYaml {
    image: String,
    resolution: f64,
    origin: [f64; 3],
    negate: bool,
    occupied_thresh: f64,
    free_thresh: f64,
    mode: MapMode,
}

impl MapYaml {
    /// map_server files are flat `key: value` lines; this reads exactly that subset of YAML and
    /// refuses anything it does not understand rather than guessing.
    fn parse(text: &str, path: &Path) -> Result<Self, MapError> {
        let mut image = None;
        let mut resolution = None;
        let mut origin = None;
        let (mut negate, mut occupied_thresh, mut free_thresh, mut mode) =
            (false, 0.65, 0.196, MapMode::Trinary);
        let yaml_error = |line: usize, reason: String| MapError::Yaml {
            path: path.into(),
            line,
            reason,
        };
        for (index, raw) in text.lines().enumerate() {
            let line_number = index + 1;
            let line = raw.split('#').next().unwrap_or("").trim();
            if line.is_empty() {
                continue;
            }
            let (key, value) = line.split_once(':').ok_or_else(|| {
                yaml_error(line_number, format!("expected `key: value`, got {line:?}"))
            })?;
            let value = value.trim().trim_matches(|c| c == '"' || c == '\'');
            let number = |field: &'static str| {
                value.parse::<f64>().map_err(|_| MapError::Field {
                    path: path.into(),
                    field,
                    reason: format!("not a number: {value:?}"),
                })
            };
            match key.trim() {
                "image" => image = Some(value.to_string()),
                "resolution" => resolution = Some(number("resolution")?),
                "negate" => negate = number("negate")? != 0.0,
                "occupied_thresh" => occupied_thresh = number("occupied_thresh")?,
                "free_thresh" => free_thresh = number("free_thresh")?,
                "mode" => {
                    mode = match value {
                        "trinary" => MapMode::Trinary,
                        "scale" => MapMode::Scale,
                        "raw" => MapMode::Raw,
                        other => {
                            return Err(MapError::Field {
                                path: path.into(),
                                field: "mode",
                                reason: format!("{other:?}, not trinary, scale or raw"),
                            })
                        }
                    }
                }
                "origin" => {
                    let inner = value.trim_start_matches('[').trim_end_matches(']');
                    let parts: Result<Vec<f64>, _> =
                        inner.split(',').map(|p| p.trim().parse::<f64>()).collect();
                    match parts.as_deref() {
                        Ok([x, y, yaw]) => origin = Some([*x, *y, *yaw]),
                        _ => {
                            return Err(MapError::Field {
                                path: path.into(),
                                field: "origin",
                                reason: format!("{value:?}, not [x, y, yaw]"),
                            })
                        }
                    }
                }
                other => return Err(yaml_error(line_number, format!("unknown field {other:?}"))),
            }
        }
        let missing = |field: &'static str| MapError::Field {
            path: path.into(),
            field,
            reason: "missing".into(),
        };
        let resolution = resolution.ok_or_else(|| missing("resolution"))?;
        if !(resolution.is_finite() && resolution > 0.0) {
            return Err(MapError::Field {
                path: path.into(),
                field: "resolution",
                reason: format!("{resolution}, not > 0"),
            });
        }
        if !(0.0..=1.0).contains(&free_thresh)
            || !(0.0..=1.0).contains(&occupied_thresh)
            || free_thresh > occupied_thresh
        {
            return Err(MapError::Field {
                path: path.into(),
                field: "free_thresh",
                reason: format!("{free_thresh} with occupied_thresh {occupied_thresh}: need 0 <= free <= occupied <= 1"),
            });
        }
        Ok(Self {
            image: image.ok_or_else(|| missing("image"))?,
            resolution,
            origin: origin.ok_or_else(|| missing("origin"))?,
            negate,
            occupied_thresh,
            free_thresh,
            mode,
        })
    }
}

/// Exact Euclidean distance transform (Felzenszwalb and Huttenlocher 2012), in cells: for every
/// cell, the distance to the nearest `true` cell (`f64::INFINITY`-like large value if none).
pub fn distance_field(occupied: &[bool], width: usize, height: usize) -> Vec<f64> {
    const FAR: f64 = 1e12;
    let mut squared: Vec<f64> = occupied
        .iter()
        .map(|o| if *o { 0.0 } else { FAR })
        .collect();
    let longest = width.max(height);
    let mut line = vec![0.0; longest];
    let mut out = vec![0.0; longest];
    let mut hull = vec![0usize; longest];
    let mut bounds = vec![0.0; longest + 1];
    for i in 0..width {
        for j in 0..height {
            line[j] = squared[j * width + i];
        }
        squared_distance_1d(&line[..height], &mut out[..height], &mut hull, &mut bounds);
        for j in 0..height {
            squared[j * width + i] = out[j];
        }
    }
    for j in 0..height {
        line[..width].copy_from_slice(&squared[j * width..(j + 1) * width]);
        squared_distance_1d(&line[..width], &mut out[..width], &mut hull, &mut bounds);
        squared[j * width..(j + 1) * width].copy_from_slice(&out[..width]);
    }
    squared.into_iter().map(f64::sqrt).collect()
}

/// The lower envelope of parabolas rooted at `f`: `out[q] = min_p (q - p)^2 + f[p]`.
fn squared_distance_1d(f: &[f64], out: &mut [f64], hull: &mut [usize], bounds: &mut [f64]) {
    let n = f.len();
    if n == 0 {
        return;
    }
    let mut k = 0usize;
    hull[0] = 0;
    bounds[0] = f64::NEG_INFINITY;
    bounds[1] = f64::INFINITY;
    let intersection = |q: usize, p: usize| {
        ((f[q] + (q * q) as f64) - (f[p] + (p * p) as f64)) / (2.0 * q as f64 - 2.0 * p as f64)
    };
    for q in 1..n {
        let mut s = intersection(q, hull[k]);
        while s <= bounds[k] {
            k -= 1;
            s = intersection(q, hull[k]);
        }
        k += 1;
        hull[k] = q;
        bounds[k] = s;
        bounds[k + 1] = f64::INFINITY;
    }
    k = 0;
    for (q, value) in out.iter_mut().enumerate() {
        while bounds[k + 1] < q as f64 {
            k += 1;
        }
        let p = hull[k];
        let d = q as f64 - p as f64;
        *value = d * d + f[p];
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_saved_map_reads_back_identically() {
        let dir = std::env::temp_dir().join(format!("rosmap-test-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let mut map = OccupancyMap::new_free(40, 30, 0.05, -1.0, 2.0);
        map.fill_rect(0.0, 2.0, 0.3, 3.4, Cell::Occupied);
        map.set(0, 0, Cell::Unknown);
        let yaml = dir.join("m.yaml");
        map.save(&yaml).unwrap();
        assert_eq!(OccupancyMap::load(&yaml).unwrap(), map);
        // A binary PGM, as map_saver writes and every map_server reads (not PAM's `P7`), its
        // first row the map's top: the unknown cell at (0, 0) is the last row's first pixel.
        let pgm = std::fs::read(dir.join("m.pgm")).unwrap();
        assert!(pgm.starts_with(b"P5\n"), "{:?}", &pgm[..8]);
        assert_eq!(pgm[pgm.len() - 40..pgm.len() - 38], [205, 254]);
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_map_saved_over_another_replaces_it_whole_and_leaves_nothing_beside_it() {
        let dir = std::env::temp_dir().join(format!("rosmap-over-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let yaml = dir.join("grown.yaml");
        let mut map = OccupancyMap::new_free(40, 30, 0.05, 0.0, 0.0);
        map.save(&yaml).unwrap();
        // A reader holding the first image open goes on reading it whole while the second
        // replaces it: the new one is a new file, renamed over the old name.
        let mut first = std::fs::File::open(dir.join("grown.pgm")).unwrap();
        map.fill_rect(0.0, 0.0, 0.5, 0.5, Cell::Occupied);
        map.save(&yaml).unwrap();
        let mut before = Vec::new();
        std::io::Read::read_to_end(&mut first, &mut before).unwrap();
        assert!(before.iter().rev().take(40 * 30).all(|&v| v == 254));
        assert_eq!(OccupancyMap::load(&yaml).unwrap(), map);
        let mut names: Vec<String> = std::fs::read_dir(&dir)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        names.sort();
        assert_eq!(names, ["grown.pgm", "grown.yaml"]);
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn bad_yaml_names_the_field() {
        let path = Path::new("x.yaml");
        let error =
            MapYaml::parse("image: a.pgm\nresolution: -1\norigin: [0,0,0]\n", path).unwrap_err();
        assert!(error.to_string().contains("resolution"), "{error}");
        let error =
            MapYaml::parse("image: a.pgm\nresolution: 0.05\norigin: [0,0]\n", path).unwrap_err();
        assert!(error.to_string().contains("origin"), "{error}");
        let error = MapYaml::parse(
            "image: a.pgm\nresolution: 0.05\norigin: [0,0,0]\nbogus: 1\n",
            path,
        )
        .unwrap_err();
        assert!(error.to_string().contains("bogus"), "{error}");
    }

    #[test]
    fn the_real_lse_arena_map_reads() {
        let Some(dir) = crate::shared_data_dir() else {
            return;
        };
        let map = OccupancyMap::load(&dir.join("maps/lse_arena.yaml")).unwrap();
        let occupied = map.cells.iter().filter(|c| **c == Cell::Occupied).count();
        let free = map.cells.iter().filter(|c| **c == Cell::Free).count();
        assert!(
            occupied > 100 && free > occupied,
            "occupied {occupied}, free {free}"
        );
    }
}
