<?xml version="1.0"?>
<package format="2">
  <name>apc_drake</name>
  <version>0.1.0</version>
  <description>SDFormat models of apc_drake: the tilted-rotor hexarotor with its tool, and a rigid wall.</description>
  <maintainer email="apc-drake@example.org">apc_drake developers</maintainer>
  <license>BSD-3-Clause</license>
</package>
