<?xml version="1.0"?>
<mavlink>
  <!-- Skein private MAVLink dialect: thrust/torque commands to the SITL plant, simulator ground truth, link stats.
       common.xml, standard.xml and minimal.xml next to this file are unmodified vendored copies of
       pymavlink 2.4.50's pymavlink/dialects/v20/*.xml, so that the include resolves offline and the generated
       ids/CRCs do not change with whatever pymavlink happens to be installed.
       Message ids and MAV_CMD values 53000-53099 are unused by every public dialect shipped with pymavlink.
       Frames: world NED, body FRD, as everywhere in MAVLink (ENU/FLU conversions live in mavlink_dialect/frames.py).
       After editing, run `python -m mavlink_dialect.generate`. -->
  <include>common.xml</include>
  <version>3</version>
  <dialect>53</dialect>
  <enums>
    <enum name="MAV_CMD">
      <!-- Skein-specific commands, sent with COMMAND_LONG and answered with COMMAND_ACK. -->
      <entry value="53000" name="MAV_CMD_SKEIN_SIM_RESET" hasLocation="false" isDestination="false">
        <description>Reset the simulation: simulated time back to 0, the vehicle to its configured initial state, disarmed. Params 2-7 are unused (send 0).</description>
        <param index="1" label="Seed" minValue="-1">Seed of the simulator's random number generator (integer, 0 to 2^24 so that it survives the float32 param exactly), or -1 to keep the current seed.</param>
      </entry>
      <entry value="53001" name="MAV_CMD_SKEIN_FAILSAFE_CLEAR" hasLocation="false" isDestination="false">
        <description>Leave failsafe and accept THRUST_TORQUE_TARGET commands again while armed. Params 1-7 are unused (send 0).</description>
      </entry>
    </enum>
  </enums>
  <messages>
    <message id="53000" name="THRUST_TORQUE_TARGET">
      <description>Ground to vehicle: collective thrust and body torque the vehicle should apply, saturated by the plant's rotor limits.</description>
      <field type="uint64_t" name="time_usec" units="us">Simulated time (us) of the telemetry sample this command answers, so the vehicle can measure the control loop latency.</field>
      <field type="uint8_t" name="target_system">System ID of the vehicle this command is for.</field>
      <field type="uint8_t" name="target_component">Component ID of the vehicle this command is for.</field>
      <field type="float" name="thrust" units="N">Collective thrust (N), along the body up axis (i.e. along -z of body FRD), must be &gt;= 0.</field>
      <field type="float[3]" name="torque" units="N.m">Torque (N.m) about the body FRD axes x, y, z.</field>
    </message>
    <message id="53001" name="SKEIN_GROUND_TRUTH">
      <description>Vehicle to ground: true simulator state that a real vehicle could not measure; for logging, evaluation and tests, never for control.</description>
      <field type="uint64_t" name="time_usec" units="us">Simulated time (us) of this sample.</field>
      <field type="float[3]" name="wind_ned" units="m/s">True wind (m/s) in world NED: velocity of the air mass relative to the ground (the direction the air moves towards).</field>
      <field type="float[3]" name="force_aero_ned" units="N">True aerodynamic force (N) on the vehicle, world NED.</field>
      <field type="float[3]" name="torque_aero_frd" units="N.m">True aerodynamic torque (N.m) on the vehicle, body FRD.</field>
      <field type="float[4]" name="rotor_speed">Speed of rotors 1..4, in the plant's rotor-speed units (the units of w_max in the vehicle configuration).</field>
      <field type="float[3]" name="accel_ned" units="m/s/s">True linear acceleration (m/s^2) of the centre of mass, world NED (gravity included in the dynamics, not a specific force).</field>
      <field type="float[3]" name="euler_accel" units="rad/s/s">True second time derivatives (rad/s^2) of roll, pitch, yaw, in MAVLink's NED/FRD Euler convention (ZYX).</field>
      <field type="float" name="thrust_applied" units="N">Collective thrust (N) actually applied, after rotor saturation.</field>
      <field type="float[3]" name="torque_applied_frd" units="N.m">Torque (N.m) actually applied, body FRD, after rotor saturation.</field>
      <field type="uint8_t" name="saturated_rotors" display="bitmask">Bitmask: bit i set when rotor i+1 is at 0 or at w_max.</field>
      <field type="uint8_t" name="on_ground">1 when the vehicle rests on the ground, 0 otherwise.</field>
    </message>
    <message id="53002" name="SKEIN_LINK_STATS">
      <description>Vehicle to ground, 1 Hz: counters of the vehicle's MAVLink receiver, cumulative since the vehicle process started (uint32, wrap around).</description>
      <field type="uint64_t" name="time_usec" units="us">Simulated time (us) of this report.</field>
      <field type="uint32_t" name="rx_frames">Frames parsed successfully.</field>
      <field type="uint32_t" name="bad_frames">Frames dropped for bad CRC, bad length or garbage bytes.</field>
      <field type="uint32_t" name="wrong_target">Frames addressed to another system ID, ignored.</field>
      <field type="uint32_t" name="bad_values">Commands rejected for NaN, infinite or out-of-range values.</field>
      <field type="uint32_t" name="saturated_commands">Commands beyond what the rotors can produce, applied saturated.</field>
      <field type="uint32_t" name="refused_commands">Commands refused, e.g. while disarmed or in failsafe.</field>
      <field type="uint32_t" name="unknown_messages">Valid frames of message types the vehicle does not handle.</field>
      <extensions/>
      <field type="uint32_t" name="unsigned_frames">Signing on: valid frames refused because they were not signed (MAVLink 1 included). Not counted in rx_frames.</field>
      <field type="uint32_t" name="bad_signatures">Signing on: valid frames refused because their signature does not match the vehicle's key. Not counted in rx_frames.</field>
      <field type="uint32_t" name="replayed_frames">Signing on: correctly signed frames refused as replays (timestamp not newer than the last of their stream, or a new stream more than a minute behind). Not counted in rx_frames.</field>
      <field type="uint32_t" name="injected_losses">Datagrams dropped on purpose by the plant's loss option (--loss-rate, fault injection for tests), received and sent.</field>
    </message>
  </messages>
</mavlink>
