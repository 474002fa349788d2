# Closed vertebra surface meshes (one file per level: L3.ply, L3_whole.obj, patient7_L3.stl)
# wrapped in procedural soft tissue of a chosen synthetic human (keys = keywords of
# psp.anatomy.library.imported_instances and psp.anatomy.mesh.load_mesh_anatomy):
#   python -m psp.train +experiment=individual anatomy=mesh anatomy.path=DIR anatomy.units=m \
#       anatomy.axes=x:anterior,y:left,z:superior human=patient
_target_: psp.anatomy.library.imported_instances
source: mesh
humans: [patient]
path: null                               # required: the folder (or files) of meshes
units: null                              # mm | m; null = inferred from size (ambiguous -> error)
axes: "x:anterior,y:left,z:superior"     # what the mesh's x, y, z point to
human: Duke                              # whose soft tissue (fat, muscle, canal, vessels) wraps the bone
levels: [L1, L2, L3, L4, L5]
sides: [left, right]
spacing: 1.0
cache: true
