# One caption per figure under docs/figures/, shown under it in the gallery
# (docs/hooks/gallery.py; a figure without a caption fails the build).
compare_energies/accuracy.png: >-
  Each smoothing row against the analytic surface (ball, torus, cube at 24³ and 40³): mean
  and maximum distance of the conforming surface's points, in lattice units, and the
  volume error in %. energy + data is the most accurate; relax, energy and area shrink the
  object, most of all on the cube, whose edges they round.
compare_energies/criteria.png: >-
  Every criterion after smoothing divided by its value on the extracted mesh, per mesh:
  rows what was optimised, columns what was measured (below 1, green: improved). Minimising
  vector does not bring vector below relax's except on the cube (see how-to-choose).
compare_energies/renders.png: >-
  The 24³ ball, torus and cube as extracted and after each row of the comparison: relax
  and energy look alike; vector and bending keep the staircase; energy + data is the
  smoothest ball and torus and keeps the cube's faces flat.
convergence/ball32.png: >-
  Every solver of dmtjax.optimize on the 32³ ball, minimising energy (left) and vector
  (right), one dmtjax.plot.convergence grid per row: the objective above the best value
  any solver reached, against steps and against seconds without compilation, the relative
  stationarity residual and the Frank-Wolfe gap.
convergence/epi.png: >-
  The same on nibabel's EPI example (88k vertices, float32, an unknown band between t_out
  200 and t_in 300). Minimising vector from relax's result gets far less below relax
  here than on the ball: 1.2 % against 43-49 % (see how-to-choose and the experiment's
  table).
posthoc_vs_constrained/sections.png: >-
  One z slice of the 40³ ball, the 40³ cube and the EPI scan after 100 iterations: marching
  cubes and the DMT fan mesh smoothed without constraint (Laplacian, Taubin) against
  dmtjax.relax and dmtjax.optimize, whose vertices stay in their simplices.
posthoc_vs_constrained/wrong_points.png: >-
  Top: lattice points on the wrong side of the surface against iterations (0 plotted at the
  bottom of the log axis); unconstrained smoothing puts points on the wrong side within 1
  to 20 iterations, the constrained solvers never do. Bottom: enclosed volume relative to
  the unsmoothed surface.
real_scan/epi_3d.png: >-
  nibabel's EPI example (first volume, t_out 200, t_in 300) as extracted and after
  optimize energy (FISTA), in millimetres.
real_scan/epi_slices.png: >-
  The EPI surface on the three central slices (top) and zoomed on the z slice (bottom):
  the extracted, relaxed and optimised conforming surfaces over the inside, outside and
  unknown voxels.
real_scan/histograms.png: >-
  The voxel densities with the thresholds used: the MNI152 template's brain voxels, between
  its grey- and white-matter peaks (left), and the EPI example on a log count (right); the
  shaded band is unknown.
real_scan/mni152_3d.png: >-
  The MNI152 template's white-matter surface (t_out 0.729, t_in 0.801) as extracted and
  after optimize energy (FISTA), in millimetres.
real_scan/mni152_slices.png: >-
  The MNI152 surface on the three central slices (top) and zoomed on the z slice (bottom).
thesis_spheres/cube.png: >-
  A box of inside voxels (structured lattice) before and after 100 Jacobi steps, coloured
  by the vector criterion c(v), and its mean on the box's faces, edges and corners: on the
  faces it falls from 0.30 to 0.04, on the edges and corners it stays about 0.2 (structured;
  Delaunay alike, with 0.11 on the faces).
thesis_spheres/energy.png: >-
  The energy criterion over 100 iterations for all 8 (tessellation, schedule, projection)
  runs on the 32³ and 8³ balls, relative to iteration 0: it falls to 0.51–0.59 of its start
  within about 20 iterations and then stays.
thesis_spheres/mesh_ball32_delaunay.png: >-
  The 32³ ball, Delaunay tessellation of the lattice points: extracted, after 100 Jacobi
  steps, and coloured by c(v).
thesis_spheres/mesh_ball32_structured.png: >-
  The 32³ ball, Kuhn (structured) tessellation: extracted, after 100 Jacobi steps, and
  coloured by c(v) (the thesis' figures 9–11).
thesis_spheres/mesh_ball8_delaunay.png: >-
  The 8³ ball, Delaunay tessellation: extracted, after 100 Jacobi steps, and coloured by
  c(v).
thesis_spheres/mesh_ball8_structured.png: >-
  The 8³ ball, Kuhn tessellation: extracted, after 100 Jacobi steps, and coloured by c(v)
  (the thesis' figures 12–14).
thesis_spheres/oscillation.png: >-
  The largest vertex move per iteration (top) and whether consecutive moves go the same
  way (bottom, 0 is a period-2 oscillation): only the thesis' bounding projection with
  Jacobi steps on the 32³ Delaunay ball keeps oscillating.
thesis_spheres/single_point.png: >-
  One inside voxel among outside ones: the surface shrinks onto the margin corner of its
  simplices (middle: at the same scale it is a dot; right: zoomed 255 times); its volume
  falls to about 1e-7 (structured) and 1e-8 (Delaunay) and stays there.
thesis_spheres/vector_ball32.png: >-
  The vector criterion on the 32³ ball over 100 iterations (left) and zoomed, continued to
  300 (right, dots at the minimum): it is lowest after 9 to 15 iterations and then rises
  slightly, so more iterations do not always give a smoother result.
thesis_spheres/vector_ball8.png: >-
  The same on the 8³ ball, continued to 1000 iterations.
