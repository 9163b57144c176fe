%YAML 1.2
---
image_width: 640
image_height: 512
M1: !!opencv-matrix
   rows: 3
   cols: 3
   dt: d
   data: [ 512., 0., 319.5, 0., 512., 255.5, 0., 0., 1. ]
D1: !!opencv-matrix
   rows: 1
   cols: 5
   dt: d
   data: [ 0., 0., 0., 0., 0. ]
M2: !!opencv-matrix
   rows: 3
   cols: 3
   dt: d
   data: [ 512., 0., 319.5, 0., 512., 255.5, 0., 0., 1. ]
D2: !!opencv-matrix
   rows: 1
   cols: 5
   dt: d
   data: [ 0., 0., 0., 0., 0. ]
R: !!opencv-matrix
   rows: 3
   cols: 3
   dt: d
   data: [ 1., 0., 0., 0., 1., 0., 0., 0., 1. ]
T: !!opencv-matrix
   rows: 1
   cols: 3
   dt: d
   data: [ -4.2000000000000002, 0., 0. ]
