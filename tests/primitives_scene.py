"""A small scene with every primitive geom type, for renderer tests (not a test module)."""

PRIMITIVES_XML = """
<mujoco>
  <visual><headlight ambient="0.3 0.3 0.3"/></visual>
  <worldbody>
    <light directional="true" dir="0.3 0.2 -1"/>
    <geom name="floor" type="plane" size="3 3 0.1" rgba="0.4 0.4 0.4 1"/>
    <geom name="sphere" type="sphere" pos="-0.5 -0.5 0.3" size="0.25" rgba="1 0 0 1"/>
    <geom name="capsule" type="capsule" fromto="0.2 -0.7 0.2 0.7 -0.2 0.6" size="0.12"/>
    <geom name="box" type="box" pos="0.5 0.5 0.25" euler="0.3 0.5 0.7" size="0.25 0.15 0.2"/>
    <geom name="cylinder" type="cylinder" pos="-0.5 0.5 0.3" euler="0.8 0.2 0" size="0.2 0.25"/>
    <geom name="ellipsoid" type="ellipsoid" pos="0 0 0.35" euler="0.4 0.9 0.1"
          size="0.3 0.15 0.1"/>
    <geom name="hidden" type="sphere" pos="0 0 1.0" size="0.2" group="3"/>
    <geom name="clear" type="box" pos="0 0 1.5" size="0.3 0.3 0.3" rgba="1 1 1 0"/>
    <camera name="top" pos="0 -1.2 2.6" xyaxes="1 0 0 0 0.9 0.44"/>
    <camera name="side" pos="2.2 0.3 0.7" xyaxes="-0.2 1 0 -0.1 0 1" fovy="60"/>
  </worldbody>
</mujoco>
"""
