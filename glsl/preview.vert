/* Full-region quad for the CPU preview image: `pos` is already in clip space ([-1, 1]^2). */
void main()
{
  uv = pos * 0.5 + 0.5;
  gl_Position = vec4(pos, 0.0, 1.0);
}
