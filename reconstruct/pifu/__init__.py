"""Multi-view pixel-aligned implicit functions (PIFu, and its RGB-D variant with Function4D's truncated
projective SDF feature) for calibrated RGB-D rigs. See docs/pifu.md."""
