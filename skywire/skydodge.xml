<?xml version="1.0"?>
<!--
  skydodge MAVLink 2 dialect: common.xml plus three SITL-only messages.

  Everything defined here is SITL-ONLY ground truth from the simulator (simbridge's lockstep bridge).
  No flight controller sends these, and no vision policy may read them: only a runtime that declares
  privileged = True (the teacher) receives SKYDODGE_PRIVILEGED. The message ids (54000-54002) are not
  allocated in any dialect pymavlink ships.

  Python code is generated from this file by pymavlink's mavgen at first use (skywire.mavlink) into a
  user cache folder keyed by this file's hash; it is never committed and never edited by hand.
-->
<mavlink>
  <include>common.xml</include>
  <version>3</version>
  <dialect>54</dialect>
  <enums>
    <enum name="SKYDODGE_EVENT_TYPE">
      <description>SITL-only: what a SKYDODGE_EVENT reports.</description>
      <entry value="1" name="SKYDODGE_EVENT_GATE_PASSED">
        <description>The drone passed the current gate; detail = index of the gate passed.</description>
      </entry>
      <entry value="2" name="SKYDODGE_EVENT_CRASH">
        <description>The episode ended in a crash; detail = SKYDODGE_CRASH_CAUSE.</description>
      </entry>
      <entry value="3" name="SKYDODGE_EVENT_PROJECTILE_FIRED">
        <description>A projectile was launched at the drone; value = projectiles fired this episode.</description>
      </entry>
      <entry value="4" name="SKYDODGE_EVENT_PROJECTILE_AVOIDED">
        <description>Projectiles went past without a hit; value = how many in this control step.</description>
      </entry>
      <entry value="5" name="SKYDODGE_EVENT_EPISODE_END">
        <description>The episode ended; detail = SKYDODGE_CRASH_CAUSE (0: finished or timed out), value = its duration in seconds.</description>
      </entry>
      <entry value="6" name="SKYDODGE_EVENT_RUN_END">
        <description>The bridge has flown every layout it serves; the companion may disconnect.</description>
      </entry>
    </enum>
    <enum name="SKYDODGE_CRASH_CAUSE">
      <description>SITL-only: how an episode ended (the order of simbridge.sim.CRASH_CAUSES).</description>
      <entry value="0" name="SKYDODGE_CRASH_NONE"><description>No crash (finished or timed out).</description></entry>
      <entry value="1" name="SKYDODGE_CRASH_PROJECTILE"><description>Hit by a projectile.</description></entry>
      <entry value="2" name="SKYDODGE_CRASH_GATE"><description>Touched a gate frame.</description></entry>
      <entry value="3" name="SKYDODGE_CRASH_GROUND"><description>Touched the ground.</description></entry>
      <entry value="4" name="SKYDODGE_CRASH_TILT"><description>Tilted past the limit.</description></entry>
      <entry value="5" name="SKYDODGE_CRASH_BOUNDS"><description>Left the course bounds.</description></entry>
      <entry value="6" name="SKYDODGE_CRASH_MISSED"><description>Flew past the current gate without passing it.</description></entry>
    </enum>
  </enums>
  <messages>
    <message id="54000" name="SKYDODGE_EPISODE">
      <description>SITL-only. An episode starts: sent by the bridge before the episode's first HIL_SENSOR. The companion resets its policy's history on it.</description>
      <field type="uint64_t" name="time_usec" units="us">Simulation time of the episode's first sensor sample (the bridge's clock, monotonic over the run).</field>
      <field type="uint32_t" name="layout_seed">Layout (course) seed.</field>
      <field type="uint16_t" name="layout">Index of the layout in this run.</field>
      <field type="uint16_t" name="episode">Index of the episode on this layout.</field>
      <field type="uint16_t" name="physics_hz" units="Hz">Physics rate: one HIL_SENSOR per physics step.</field>
      <field type="uint16_t" name="ctrl_hz" units="Hz">Control rate: the policy runs on every (physics_hz / ctrl_hz)-th sample.</field>
      <field type="uint8_t" name="n_gates">Gates in the course.</field>
      <field type="uint8_t" name="projectiles">1 when projectiles are fired, else 0.</field>
    </message>
    <message id="54001" name="SKYDODGE_PRIVILEGED">
      <description>SITL-only ground truth for the privileged teacher, at each control tick, sent before that tick's HIL_SENSOR. Never available on a real drone; vision policies must not read it.</description>
      <field type="uint64_t" name="time_usec" units="us">Simulation time of the sensor sample it belongs to.</field>
      <field type="float[20]" name="privileged">Privileged vector in the layout of simbridge.sim (obs[13:33]): current gate centre in body FLU (3, m), its relative roll/pitch/yaw (3, rad), two projectile slots of body-frame position (3, m), distance (1, m), relative velocity in body frame (3, m/s); zeros for empty slots.</field>
      <field type="uint8_t" name="gate_index">Index of the current gate (n_gates once all are passed).</field>
    </message>
    <message id="54002" name="SKYDODGE_EVENT">
      <description>SITL-only. Something happened in the task: gate passed, crash, projectile fired or avoided, episode end, run end.</description>
      <field type="uint64_t" name="time_usec" units="us">Simulation time of the control tick it happened in.</field>
      <field type="float" name="value">Type-dependent value (see SKYDODGE_EVENT_TYPE).</field>
      <field type="uint16_t" name="episode">Index of the episode on its layout.</field>
      <field type="uint8_t" name="type" enum="SKYDODGE_EVENT_TYPE">Event type.</field>
      <field type="uint8_t" name="detail">Type-dependent detail (see SKYDODGE_EVENT_TYPE).</field>
      <field type="uint8_t" name="gates_passed">Gates passed so far in this episode.</field>
    </message>
  </messages>
</mavlink>
