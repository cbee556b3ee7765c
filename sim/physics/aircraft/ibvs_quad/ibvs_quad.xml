<?xml version="1.0"?>
<!--
  The stand-in's quadcopter: a bare JSBSim rigid body. No JSBSim propulsion, aerodynamics or
  flight control: sim/physics/multicopter.py computes the rotor thrusts (motor lag, thrust
  curve), rotor drag, trim bias and the rotor torques every step and hands JSBSim the net
  body force and moment through the external_reactions below; JSBSim integrates the 6-DOF
  motion and the ground contact. Mass, inertia and gear geometry are rewritten from the
  config when the model is loaded; the values here are the defaults (1 kg quad).
  JSBSim's structural frame is x aft, y right, z up (inches or metres as tagged).
-->
<fdm_config name="ibvs_quad" version="2.0" release="BETA">
  <fileheader>
    <author>ibvs-companion project</author>
    <description>1 kg quad X rigid body driven by external forces and moments</description>
  </fileheader>
  <metrics>
    <wingarea unit="M2">0.01</wingarea>
    <wingspan unit="M">0.45</wingspan>
    <chord unit="M">0.1</chord>
    <location name="AERORP" unit="M"><x>0</x><y>0</y><z>0</z></location>
    <location name="EYEPOINT" unit="M"><x>0</x><y>0</y><z>0</z></location>
    <location name="VRP" unit="M"><x>0</x><y>0</y><z>0</z></location>
  </metrics>
  <mass_balance>
    <ixx unit="KG*M2">0.011</ixx>
    <iyy unit="KG*M2">0.011</iyy>
    <izz unit="KG*M2">0.021</izz>
    <emptywt unit="KG">1.0</emptywt>
    <location name="CG" unit="M"><x>0</x><y>0</y><z>0</z></location>
    <!-- A payload at the CG whose weight the stand-in can change in flight ("heavier
         vehicle" fault at run time); inertia/pointmass-weight-lbs[0]. -->
    <pointmass name="payload">
      <weight unit="KG">0</weight>
      <location unit="M"><x>0</x><y>0</y><z>0</z></location>
    </pointmass>
  </mass_balance>
  <ground_reactions>
    <contact type="STRUCTURE" name="gear_front_right">
      <location unit="M"><x>-0.159</x><y>0.159</y><z>0</z></location>
      <static_friction>0.8</static_friction>
      <dynamic_friction>0.5</dynamic_friction>
      <spring_coeff unit="N/M">2500</spring_coeff>
      <damping_coeff unit="N/M/SEC">60</damping_coeff>
    </contact>
    <contact type="STRUCTURE" name="gear_rear_left">
      <location unit="M"><x>0.159</x><y>-0.159</y><z>0</z></location>
      <static_friction>0.8</static_friction>
      <dynamic_friction>0.5</dynamic_friction>
      <spring_coeff unit="N/M">2500</spring_coeff>
      <damping_coeff unit="N/M/SEC">60</damping_coeff>
    </contact>
    <contact type="STRUCTURE" name="gear_front_left">
      <location unit="M"><x>-0.159</x><y>-0.159</y><z>0</z></location>
      <static_friction>0.8</static_friction>
      <dynamic_friction>0.5</dynamic_friction>
      <spring_coeff unit="N/M">2500</spring_coeff>
      <damping_coeff unit="N/M/SEC">60</damping_coeff>
    </contact>
    <contact type="STRUCTURE" name="gear_rear_right">
      <location unit="M"><x>0.159</x><y>0.159</y><z>0</z></location>
      <static_friction>0.8</static_friction>
      <dynamic_friction>0.5</dynamic_friction>
      <spring_coeff unit="N/M">2500</spring_coeff>
      <damping_coeff unit="N/M/SEC">60</damping_coeff>
    </contact>
  </ground_reactions>
  <propulsion/>
  <external_reactions>
    <force name="body_fx" frame="BODY">
      <location unit="M"><x>0</x><y>0</y><z>0</z></location>
      <direction><x>1</x><y>0</y><z>0</z></direction>
    </force>
    <force name="body_fy" frame="BODY">
      <location unit="M"><x>0</x><y>0</y><z>0</z></location>
      <direction><x>0</x><y>1</y><z>0</z></direction>
    </force>
    <force name="body_fz" frame="BODY">
      <location unit="M"><x>0</x><y>0</y><z>0</z></location>
      <direction><x>0</x><y>0</y><z>1</z></direction>
    </force>
    <moment name="body_mx" frame="BODY">
      <direction><x>1</x><y>0</y><z>0</z></direction>
    </moment>
    <moment name="body_my" frame="BODY">
      <direction><x>0</x><y>1</y><z>0</z></direction>
    </moment>
    <moment name="body_mz" frame="BODY">
      <direction><x>0</x><y>0</y><z>1</z></direction>
    </moment>
  </external_reactions>
  <aerodynamics>
    <!-- No aerodynamic coefficients: rotor drag is applied as an external force. -->
    <axis name="X"/>
    <axis name="Y"/>
    <axis name="Z"/>
    <axis name="ROLL"/>
    <axis name="PITCH"/>
    <axis name="YAW"/>
  </aerodynamics>
</fdm_config>
