/* A quad over the whole target: `pos` is in clip space ([-1, 1]^2); every fragment is a ray. */
void main()
{
  gl_Position = vec4(pos, 0.0, 1.0);
}
