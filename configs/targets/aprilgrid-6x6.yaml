# Kalibr's common 6x6 AprilGrid (tag36h11, 2-bit tag border), as in the Kalibr wiki and the EuRoC data set.
# Kalibr's own file for this board: target_type: aprilgrid, tagCols: 6, tagRows: 6, tagSize: 0.088, tagSpacing: 0.3
kind: aprilgrid
tag_cols: 6
tag_rows: 6
tag_size_m: 0.088
tag_spacing: 0.3
tag_family: tag36h11
border_bits: 2
code_offset: 0
margin_m: 0.02
