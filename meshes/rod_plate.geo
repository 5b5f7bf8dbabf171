// Rod onto a target, axisymmetric (x = r, y = z), SI units (m): the paper's §4.2 (rod on a
// 10 mm plate) and §4.3 (rod into a thick, "semi-infinite" target). Structured quads split
// into triangles. The target occupies -H <= z <= 0, the rod gap <= z <= gap + Lr.
// The rod and the target share no nodes (they meet through slide lines).
// Parameters (fesph_fenicsx.cases.rod_target_scene sets them):
//   Rr, Lr            rod radius and length, m
//   Rt, H, gap        target radius and thickness, initial gap, m
//   nr, nz            rod quads across the radius and along the length
//   nti, nto, ntz     target quads under the rod (r < Rr), outside it, through the thickness
//   pto, ptz          progressions (cell growth factors) of nto outwards and of ntz downwards
DefineConstant[
  Rr = {5e-3, Name "Parameters/Rr"}, Lr = {20e-3, Name "Parameters/Lr"},
  Rt = {30e-3, Name "Parameters/Rt"}, H = {10e-3, Name "Parameters/H"},
  gap = {1e-5, Name "Parameters/gap"},
  nr = {5, Name "Parameters/nr"}, nz = {20, Name "Parameters/nz"},
  nti = {5, Name "Parameters/nti"}, nto = {25, Name "Parameters/nto"},
  ntz = {10, Name "Parameters/ntz"},
  pto = {1, Name "Parameters/pto"}, ptz = {1, Name "Parameters/ptz"}
];
If (Rt <= Rr || H <= 0 || Lr <= 0 || Rr <= 0 || gap < 0)
  Error("rod_plate.geo: need Rt > Rr > 0, H > 0, Lr > 0, gap >= 0");
EndIf
// rod
Point(1) = {0, gap, 0};
Point(2) = {Rr, gap, 0};
Point(3) = {Rr, gap + Lr, 0};
Point(4) = {0, gap + Lr, 0};
Line(1) = {1, 2};
Line(2) = {2, 3};
Line(3) = {3, 4};
Line(4) = {4, 1};
Curve Loop(1) = {1, 2, 3, 4};
Plane Surface(1) = {1};
Transfinite Curve{1, 3} = nr + 1;
Transfinite Curve{2, 4} = nz + 1;
Transfinite Surface{1} = {1, 2, 3, 4} Alternate;
// target: an inner column under the rod and an outer ring
Point(11) = {0, -H, 0};
Point(12) = {Rr, -H, 0};
Point(13) = {Rt, -H, 0};
Point(14) = {Rt, 0, 0};
Point(15) = {Rr, 0, 0};
Point(16) = {0, 0, 0};
Line(11) = {11, 12};
Line(12) = {12, 13};
Line(13) = {13, 14};
Line(14) = {14, 15};
Line(15) = {15, 16};
Line(16) = {16, 11};
Line(17) = {12, 15};
Curve Loop(11) = {11, 17, 15, 16};
Plane Surface(11) = {11};
Curve Loop(12) = {12, 13, 14, -17};
Plane Surface(12) = {12};
Transfinite Curve{11, 15} = nti + 1;
Transfinite Curve{12} = nto + 1 Using Progression pto;
Transfinite Curve{14} = nto + 1 Using Progression 1 / pto;
Transfinite Curve{16} = ntz + 1 Using Progression ptz;  // downwards: cells grow with depth
Transfinite Curve{17, 13} = ntz + 1 Using Progression 1 / ptz;  // upwards
Transfinite Surface{11} = {11, 12, 15, 16} Alternate;
Transfinite Surface{12} = {12, 13, 14, 15} Alternate;
Physical Surface("rod", 1) = {1};
Physical Surface("target", 2) = {11, 12};
Physical Curve("axis", 21) = {4, 16};
