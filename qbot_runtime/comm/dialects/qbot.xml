<?xml version="1.0"?>
<mavlink>
  <!-- qbot-runtime state packets (docs/design.md section 5).                          -->
  <!-- A minimal private dialect: it includes nothing, not even common.xml, since  -->
  <!-- the robots exchange one message only. Message id 42100 lies outside every   -->
  <!-- range allocated in pymavlink's all.xml (icarous ends at 42099).             -->
  <!-- The sender id is the MAVLink system id of the header, not a field.          -->
  <!-- Wire order (MAVLink 2 sorts fields by type size, stable):                   -->
  <!--   uint32 time_boot_ms, float x, y, px, py, int16 vx, vy, uint8 events       -->
  <!-- = 25 bytes: 37 on the wire unsigned, 50 signed (84-byte Zigbee broadcast).  -->
  <!-- Trailing zero bytes are truncated as MAVLink 2 requires (events = 0 mod 256 -->
  <!-- gives 36/49 bytes); the receiver pads them back.                            -->
  <version>1</version>
  <dialect>0</dialect>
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
    </message>
  </messages>
</mavlink>
