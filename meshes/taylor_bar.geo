// Taylor bar of the paper's §4.1, axisymmetric (x = r, y = z), SI units (m).
// Structured: nr x nz quads, each split into triangles. Parameters (override with
// fesph_fenicsx.scene.Scene.from_file(path, ..., parameters={"nr": 14, ...}) or gmsh -setnumber):
//   R, L        radius and length of the bar, m
//   nr, nz      quads across the radius and along the length (paper: 7 x 47)
//   diagonal    0 = alternating diagonals ("Alternate"), 1 = all one way ("Right")
DefineConstant[
  R = {3.8e-3, Name "Parameters/R"},
  L = {25.4e-3, Name "Parameters/L"},
  nr = {7, Name "Parameters/nr"},
  nz = {47, Name "Parameters/nz"},
  diagonal = {0, Name "Parameters/diagonal"}
];
Point(1) = {0, 0, 0};
Point(2) = {R, 0, 0};
Point(3) = {R, L, 0};
Point(4) = {0, L, 0};
Line(1) = {1, 2};  // impact face
Line(2) = {2, 3};  // mantle
Line(3) = {3, 4};  // rear face
Line(4) = {4, 1};  // symmetry axis
Curve Loop(1) = {1, 2, 3, 4};
Plane Surface(1) = {1};
Transfinite Curve{1, 3} = nr + 1;
Transfinite Curve{2, 4} = nz + 1;
If (diagonal == 0)
  Transfinite Surface{1} = {1, 2, 3, 4} Alternate;
ElseIf (diagonal == 1)
  Transfinite Surface{1} = {1, 2, 3, 4} Right;
Else
  Error("taylor_bar.geo: diagonal must be 0 (alternate) or 1 (right), got %g", diagonal);
EndIf
Physical Surface("bar", 1) = {1};
Physical Curve("impact_face", 11) = {1};
Physical Curve("mantle", 12) = {2};
Physical Curve("rear_face", 13) = {3};
Physical Curve("axis", 14) = {4};
