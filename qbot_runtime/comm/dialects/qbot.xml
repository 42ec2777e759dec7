<?xml version="1.0"?>
<mavlink>
  <!-- qbot-runtime radio messages (docs/design.md sections 5 and 10).                 -->
  <!-- A private dialect: it includes nothing, not even common.xml (the tool dialect  -->
  <!-- of `qbot log dialect` adds minimal.xml for pymavlink's tools). Message ids      -->
  <!-- 42100-42105 lie outside every range allocated in pymavlink's all.xml (icarous   -->
  <!-- ends at 42099). The sender is the MAVLink system id of the header: a robot's id -->
  <!-- (1..249), or the station's (security.station_id, 250 by default).               -->
  <!-- QBOT_STATE wire order (MAVLink 2 sorts fields by type size, stable):            -->
  <!--   uint32 time_boot_ms, float x, y, px, py, int16 vx, vy, uint8 events           -->
  <!--   then the extension uint16 spread (not in the CRC extra: older frames decode)   -->
  <!-- = 27 bytes: 39 on the wire unsigned, 52 signed (84-byte Zigbee broadcast).      -->
  <!-- Trailing zero bytes are truncated as MAVLink 2 requires; the receiver pads them -->
  <!-- back. Signed frame sizes of the others: STATUS 66, INFO 69, STATION_HEARTBEAT   -->
  <!-- 36, COMMAND 73, COMMAND_ACK 37 bytes.                                           -->
  <version>2</version>
  <dialect>0</dialect>
  <enums>
    <enum name="QBOT_COMMAND_ID">
      <description>What the station asks of the robots (QBOT_COMMAND.command).</description>
      <entry value="1" name="QBOT_CMD_ARM"><description>Check readiness and wait for START, motors at zero.</description></entry>
      <entry value="2" name="QBOT_CMD_START"><description>Start the trial at start_time_us (UTC); only an armed robot starts.</description></entry>
      <entry value="3" name="QBOT_CMD_HOLD"><description>HOLD: no new acceleration (u = 0) until RESTART; a HOLD that lasts failsafe.hold_timeout becomes a STOP.</description></entry>
      <entry value="4" name="QBOT_CMD_STOP"><description>STOP (e-stop): wheels to zero, latched until RESTART.</description></entry>
      <entry value="5" name="QBOT_CMD_RESTART"><description>Leave a station HOLD or a STOP (refused while a failsafe cause remains).</description></entry>
      <entry value="6" name="QBOT_CMD_DISARM"><description>Back to waiting: motors at zero, a new ARM needed before a START.</description></entry>
    </enum>
    <enum name="QBOT_ACK_RESULT">
      <description>What a robot did with a command (QBOT_COMMAND_ACK.result).</description>
      <entry value="0" name="QBOT_ACK_DONE"><description>Carried out (a START: scheduled for its time).</description></entry>
      <entry value="1" name="QBOT_ACK_REFUSED"><description>Not possible now (cause says why: a failsafe cause, or not armed).</description></entry>
      <entry value="2" name="QBOT_ACK_SUPERSEDED"><description>Older than a command already carried out for this robot: not carried out.</description></entry>
    </enum>
    <enum name="QBOT_MODE">
      <entry value="0" name="QBOT_MODE_RUN"/>
      <entry value="1" name="QBOT_MODE_HOLD"/>
      <entry value="2" name="QBOT_MODE_STOP"/>
    </enum>
    <enum name="QBOT_PHASE">
      <description>Where a station-run robot is in the trial.</description>
      <entry value="0" name="QBOT_PHASE_WAITING"><description>Motors at zero, waiting for ARM.</description></entry>
      <entry value="1" name="QBOT_PHASE_ARMED"><description>Motors at zero, waiting for START.</description></entry>
      <entry value="2" name="QBOT_PHASE_STARTING"><description>START accepted, waiting for its time.</description></entry>
      <entry value="3" name="QBOT_PHASE_RUNNING"><description>Started: the failsafe's mode says what the motors do.</description></entry>
      <entry value="4" name="QBOT_PHASE_FREE"><description>No station configured: the robot ran from its start.</description></entry>
      <entry value="5" name="QBOT_PHASE_ENDED"><description>The robot's run ended (its duration, or it was told to quit): the last status it sends.</description></entry>
    </enum>
  </enums>
  <messages>
    <message id="42100" name="QBOT_STATE">
      <description>The state a robot broadcasts when its event trigger (16)-(17) fires: hand position x_i and velocity v_i at the event, and its (fused) source estimate.</description>
      <field type="uint32_t" name="time_boot_ms" units="ms">Sender time (the sender's runtime clock) at the event, mod 2^32.</field>
      <field type="float" name="x" units="m">Hand position x_i, x.</field>
      <field type="float" name="y" units="m">Hand position x_i, y.</field>
      <field type="int16_t" name="vx" units="mm/s">Hand velocity v_i, x, rounded to 1 mm/s.</field>
      <field type="int16_t" name="vy" units="mm/s">Hand velocity v_i, y, rounded to 1 mm/s.</field>
      <field type="float" name="px" units="m">Source estimate p_s, x.</field>
      <field type="float" name="py" units="m">Source estimate p_s, y.</field>
      <field type="uint8_t" name="events">Sender's event counter, mod 256.</field>
      <extensions/>
      <field type="uint16_t" name="spread" units="mm">Spread of the sender's particle cloud (root of the trace of its covariance), 1 mm to 65535 mm (saturated); 0 = not sent (a sender before dialect 2 extensions).</field>
    </message>
    <message id="42101" name="QBOT_STATUS">
      <description>A robot's status for the station, about twice a second (station.status_rate).</description>
      <field type="uint32_t" name="time_boot_ms" units="ms">Sender time (runtime clock), mod 2^32.</field>
      <field type="float" name="x" units="m">Robot centre from mocap, x (NaN: no pose).</field>
      <field type="float" name="y" units="m">Robot centre from mocap, y.</field>
      <field type="float" name="yaw" units="rad">Heading from mocap.</field>
      <field type="float" name="px" units="m">Fused source estimate p'_s (15), x (NaN: none yet).</field>
      <field type="float" name="py" units="m">Fused source estimate p'_s (15), y.</field>
      <field type="uint32_t" name="events">Broadcast events since the start.</field>
      <field type="uint32_t" name="overruns">Control-loop ticks that missed their deadline.</field>
      <field type="uint16_t" name="fre" units="cpercent">fre_i so far, 0.01 % units.</field>
      <field type="uint16_t" name="battery_mv" units="mV">Base battery voltage; 0 = unknown.</field>
      <field type="uint8_t" name="mode" enum="QBOT_MODE">Failsafe mode.</field>
      <field type="uint8_t" name="phase" enum="QBOT_PHASE">Trial phase.</field>
      <field type="uint8_t" name="cause">Failsafe cause: 0 none, else 1 + its index in the project's cause list (docs/design.md section 10).</field>
      <field type="uint8_t" name="flags">Bit 0 trial log failed, bit 1 id conflict, bit 2 a device lost.</field>
      <field type="uint8_t" name="neighbours">Robots heard within range.</field>
    </message>
    <message id="42102" name="QBOT_INFO">
      <description>What changes seldom: software version, log file, uptime (every station.info_every statuses).</description>
      <field type="uint32_t" name="uptime_s" units="s">Seconds since the robot process started.</field>
      <field type="char[8]" name="version">qbot-runtime version.</field>
      <field type="char[32]" name="log_name">File name of the robot's trial log ("" without one).</field>
    </message>
    <message id="42103" name="QBOT_STATION_HEARTBEAT">
      <description>The station is alive (station.heartbeat_rate, 5 Hz); robots act on its loss after failsafe.station_timeout.</description>
      <field type="uint32_t" name="time_boot_ms" units="ms">Station time, mod 2^32.</field>
      <field type="uint32_t" name="session">The station's session: a random number drawn when it starts.</field>
      <field type="uint16_t" name="last_seq">Newest command sequence number of the session (0: none).</field>
      <field type="uint8_t" name="state">Bit 0: a trial is running; bit 1: the station's e-stop is in force (a STOP to all, until a RESTART).</field>
    </message>
    <message id="42104" name="QBOT_COMMAND">
      <description>A station command; resent until every addressed robot acknowledged it. Each (session, seq, command) is carried out at most once; a STOP is never given up.</description>
      <field type="uint64_t" name="start_time_us" units="us">START: the start time, UTC microseconds since 1970 (0: at once); else 0.</field>
      <field type="uint32_t" name="session">The sender's session (a random number drawn when it starts).</field>
      <field type="uint16_t" name="seq">Command sequence number within the session, from 1.</field>
      <field type="uint8_t" name="command" enum="QBOT_COMMAND_ID">What to do.</field>
      <field type="uint8_t" name="all">1: every robot (targets ignored); 0: the robots in targets.</field>
      <field type="uint8_t[32]" name="targets">Bitmap of robot ids: id i is bit i % 8 of byte i // 8.</field>
    </message>
    <message id="42105" name="QBOT_COMMAND_ACK">
      <description>A robot's acknowledgement of one command; repeated (with duplicate = 1) for every resend it hears.</description>
      <field type="uint32_t" name="session">The command's session.</field>
      <field type="uint16_t" name="seq">The command's sequence number.</field>
      <field type="uint8_t" name="command" enum="QBOT_COMMAND_ID">The command acknowledged.</field>
      <field type="uint8_t" name="result" enum="QBOT_ACK_RESULT">What the robot did (the first time).</field>
      <field type="uint8_t" name="duplicate">1: a resend of a command already handled (nothing done again).</field>
      <field type="uint8_t" name="mode" enum="QBOT_MODE">Failsafe mode after the command.</field>
      <field type="uint8_t" name="phase" enum="QBOT_PHASE">Trial phase after the command.</field>
      <field type="uint8_t" name="cause">Why it was refused, or the cause of the mode (as QBOT_STATUS.cause).</field>
    </message>
  </messages>
</mavlink>
