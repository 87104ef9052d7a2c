"""The add-on's operators (`bpy.ops.neuvol.*`): import, compress, decode, render and file
housekeeping. Each turns its properties into a call of core or of the add-on's jobs."""
