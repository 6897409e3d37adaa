<?xml version="1.0"?>
<package format="2">
  <name>shaping_models</name>
  <version>0.1.0</version>
  <description>Robot, gripper and table models of the shaping project, authored from public data.</description>
  <maintainer email="shaping@localhost">shaping</maintainer>
  <license>BSD-3-Clause</license>
</package>
