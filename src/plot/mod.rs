//! PNG plots drawn with plotters and an embedded font (no system fonts needed).
