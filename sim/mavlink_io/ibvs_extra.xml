<?xml version="1.0"?>
<mavlink>
  <version>3</version>
  <dialect>0</dialect>
  <messages>
    <message id="300" name="PROTOCOL_VERSION">
      <description>Version and capability of protocol version.</description>
      <field type="uint16_t" name="version">Currently active MAVLink version number * 100</field>
      <field type="uint16_t" name="min_version">Minimum MAVLink version supported</field>
      <field type="uint16_t" name="max_version">Maximum MAVLink version supported</field>
      <field type="uint8_t[8]" name="spec_version_hash">The first 8 bytes of the git hash</field>
      <field type="uint8_t[8]" name="library_version_hash">The first 8 bytes of the git hash</field>
    </message>
  </messages>
</mavlink>
