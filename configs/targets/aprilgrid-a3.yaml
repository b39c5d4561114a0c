# A small AprilGrid that prints on A3 paper (297 x 420 mm, portrait): 5 x 7 tags of 40 mm.
# Board with margins: 292 x 396 mm.
kind: aprilgrid
tag_cols: 5
tag_rows: 7
tag_size_m: 0.04
tag_spacing: 0.3
tag_family: tag36h11
border_bits: 2
code_offset: 0
margin_m: 0.01
